// The page's side of the wire protocol (the contract is src/hybridfluid/viewer/protocol.py).
//
// Binary frames, little-endian: a 64-byte header, then n x 3 uint16 positions quantised over
// the box lo..hi, then n uint16 colour values quantised over c_lo..c_hi.

export const PROTOCOL_VERSION = 1;
export const HEADER_BYTES = 64;
export const COLOUR_MODES = ['speed', 'density', 'pressure', 'plain'];
export const COLOUR_UNITS = { speed: 'm/s', density: 'kg/m³', pressure: 'Pa', plain: '' };
export const MAX_PARTICLES = 2_000_000;

// Header offsets (protocol.FRAME_HEADER: "<4sHHIId3f3fffB7x").
const OFF = { magic: 0, version: 4, flags: 6, seq: 8, n: 12, time: 16, lo: 24, hi: 36,
  cLo: 48, cHi: 52, mode: 56 };

const LITTLE_ENDIAN = new Uint8Array(new Uint16Array([1]).buffer)[0] === 1;

/** Read a frame's header; throws Error with a reason when it is not a valid frame. */
export function readHeader(buffer) {
  if (buffer.byteLength < HEADER_BYTES) throw new Error('frame shorter than its header');
  const dv = new DataView(buffer);
  const magic = String.fromCharCode(dv.getUint8(0), dv.getUint8(1), dv.getUint8(2), dv.getUint8(3));
  const version = dv.getUint16(OFF.version, true);
  if (magic !== 'HFF1' || version !== PROTOCOL_VERSION) {
    throw new Error(`not a version-${PROTOCOL_VERSION} frame (magic ${JSON.stringify(magic)}, version ${version})`);
  }
  const n = dv.getUint32(OFF.n, true);
  if (buffer.byteLength !== HEADER_BYTES + 8 * n) {
    throw new Error(`frame of ${buffer.byteLength} bytes does not hold ${n} particles`);
  }
  const vec = (o) => [dv.getFloat32(o, true), dv.getFloat32(o + 4, true), dv.getFloat32(o + 8, true)];
  const mode = dv.getUint8(OFF.mode);
  return {
    flags: dv.getUint16(OFF.flags, true),
    seq: dv.getUint32(OFF.seq, true),
    n,
    time: dv.getFloat64(OFF.time, true),
    lo: vec(OFF.lo),
    hi: vec(OFF.hi),
    cLo: dv.getFloat32(OFF.cLo, true),
    cHi: dv.getFloat32(OFF.cHi, true),
    colourMode: COLOUR_MODES[mode] ?? 'plain',
  };
}

function uint16View(buffer, byteOffset, count) {
  if (LITTLE_ENDIAN) return new Uint16Array(buffer, byteOffset, count);
  const dv = new DataView(buffer, byteOffset, count * 2);
  const out = new Uint16Array(count);
  for (let i = 0; i < count; i++) out[i] = dv.getUint16(2 * i, true);
  return out;
}

/**
 * Decode a frame into caller-owned arrays: positions (Float32Array, >= 3n, metres) and
 * colour (Float32Array, >= n, 0..1 over the frame's c_lo..c_hi, or over `range` [lo, hi]
 * when given: the page's smoothed or locked legend range, so that frames and legend agree;
 * values outside it are clamped). Returns the header.
 */
export function decodeFrameInto(buffer, header, positions, colour, range = null) {
  const n = header.n;
  // colour = a * u + b with u the quantised value over 0..65535
  let a = 1 / 65535;
  let b = 0;
  if (range && range[1] > range[0]) {
    const span = range[1] - range[0];
    a = (header.cHi - header.cLo) / 65535 / span;
    b = (header.cLo - range[0]) / span;
  }
  const q = uint16View(buffer, HEADER_BYTES, 3 * n);
  const c = uint16View(buffer, HEADER_BYTES + 6 * n, n);
  const [lx, ly, lz] = header.lo;
  const sx = (header.hi[0] - lx) / 65535;
  const sy = (header.hi[1] - ly) / 65535;
  const sz = (header.hi[2] - lz) / 65535;
  for (let i = 0, j = 0; i < n; i++, j += 3) {
    positions[j] = lx + q[j] * sx;
    positions[j + 1] = ly + q[j + 1] * sy;
    positions[j + 2] = lz + q[j + 2] * sz;
    const t = a * c[i] + b;
    colour[i] = t < 0 ? 0 : t > 1 ? 1 : t;
  }
  return header;
}
