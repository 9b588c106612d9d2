// Mouse forcing: with no button held, the camera ray through the mouse picks the first
// particle within the pointer radius of the ray (the server's own rule); a marker sits at the
// hit point, and the mouse's motion, taken in 3D at the hit point's depth as seen from the
// camera, is sent as a push velocity (at most ~60 a second), with the time the motion took
// (dt). Dragging with a button held is left to OrbitControls and pushes nothing. Paused, the
// pushes wait on the server for Start or Step (the page says how many).

const MIN_INTERVAL_MS = 1000 / 60;  // at most ~60 pushes a second
const STALE_MS = 200;               // a mouse still for longer than this starts afresh
const MAX_COMPONENT = 1000;         // the protocol's limit on each velocity component, m/s

export class PointerForcing {
  /**
   * options: radius() -> pointer radius (m), enabled() -> whether pushes may be sent,
   * send(push) where push = {origin, direction, velocity} (arrays of three numbers) and dt (s).
   */
  constructor(view, { radius, enabled, send, before = () => {} }) {
    this.view = view;
    this.before = before; // brings the particle positions up to date
    this.radius = radius;
    this.enabled = enabled;
    this.sendPush = send;
    this.anchor = null;    // {x, y, t}: where the mouse was at the last push (client px, ms)
    this.last = null;      // {x, y}: the mouse's last position over the canvas, no button held
    this.buttonDown = false;
    this.pushes = 0;
    this.lastPush = null;
    this.hit = null;
    const canvas = view.canvas;
    canvas.addEventListener('pointermove', (e) => this.move(e));
    canvas.addEventListener('pointerdown', () => this.down());
    // released outside the canvas too
    window.addEventListener('pointerup', (e) => { if (e.buttons === 0) this.buttonDown = false; });
    canvas.addEventListener('pointerleave', () => this.leave());
    canvas.addEventListener('pointercancel', () => this.leave());
  }

  /** The hit point (Vector3) for client coordinates, or null when the ray misses the fluid. */
  hitAt(clientX, clientY) {
    this.before();
    const { origin, direction } = this.view.rayAt(clientX, clientY);
    return { hit: this.view.hitTest(origin, direction, this.radius()), origin, direction };
  }

  down() {
    this.buttonDown = true;
    this.anchor = null;
    this.hit = null;
    this.view.showMarker(null);
  }

  leave() {
    this.anchor = null;
    this.last = null;
    this.hit = null;
    this.view.showMarker(null);
  }

  /** A new frame moved the fluid: keep the marker on it under a still mouse (no push). */
  refresh() {
    if (!this.last || this.buttonDown) return;
    const { hit } = this.hitAt(this.last.x, this.last.y);
    this.hit = hit;
    this.view.showMarker(hit, this.radius());
  }

  move(e) {
    if (e.pointerType === 'touch') return; // touch drags orbit; no hover on touch screens
    if (e.buttons !== 0 || this.buttonDown) {
      // a drag: the camera orbits; no marker, no push
      this.buttonDown = e.buttons !== 0;
      this.anchor = null;
      this.last = null;
      this.hit = null;
      this.view.showMarker(null);
      if (this.buttonDown) return;
    }
    const x = e.clientX;
    const y = e.clientY;
    this.last = { x, y };
    const { hit, origin, direction } = this.hitAt(x, y);
    const radius = this.radius();
    this.hit = hit;
    this.view.showMarker(hit, radius);
    const now = e.timeStamp || performance.now();
    if (!hit) {
      this.anchor = null;
      return;
    }
    if (!this.anchor || now - this.anchor.t > STALE_MS) {
      this.anchor = { x, y, t: now };
      return;
    }
    const elapsed = now - this.anchor.t;
    if (elapsed < MIN_INTERVAL_MS) return; // keep the anchor: the next move spans both
    if (x === this.anchor.x && y === this.anchor.y) return;
    // the mouse's motion in 3D: both positions unprojected at the hit point's depth
    const camera = this.view.camera;
    const depth = hit.clone().project(camera).z;
    const a = this.view.unprojectClient(this.anchor.x, this.anchor.y, depth);
    const b = this.view.unprojectClient(x, y, depth);
    const velocity = b.sub(a).divideScalar(elapsed / 1000);
    const biggest = Math.max(Math.abs(velocity.x), Math.abs(velocity.y), Math.abs(velocity.z));
    if (biggest > MAX_COMPONENT) velocity.multiplyScalar(MAX_COMPONENT / biggest);
    this.anchor = { x, y, t: now };
    if (!this.enabled()) return;
    // dt: how long this motion took; the server pushes at every batch for that long, so
    // that a slow frame (one substep taking longer than a display frame) still moves
    const push = {
      origin: camera.position.toArray(),
      direction: direction.toArray(),
      velocity: velocity.toArray(),
      dt: Math.min(1, elapsed / 1000),
    };
    this.sendPush(push);
    this.pushes += 1;
    this.lastPush = push;
  }
}
