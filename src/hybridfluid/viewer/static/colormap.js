// Colormaps as 256-entry RGBA lookup tables: the shader samples the same table that the
// legend draws, so the two always agree.

const clamp01 = (x) => Math.min(1, Math.max(0, x));

// Piecewise-linear ramps through [t, r, g, b] stops (sRGB, 0..1).
function ramp(stops) {
  return (t) => {
    t = clamp01(t);
    for (let i = 1; i < stops.length; i++) {
      const [t1, ...c1] = stops[i];
      if (t <= t1) {
        const [t0, ...c0] = stops[i - 1];
        const u = t1 > t0 ? (t - t0) / (t1 - t0) : 0;
        return c0.map((v, k) => v + (c1[k] - v) * u);
      }
    }
    return stops[stops.length - 1].slice(1);
  };
}

// Turbo (Mikhailov 2019), polynomial approximation.
function turbo(t) {
  t = clamp01(t);
  const r = 0.13572138 + t * (4.6153926 + t * (-42.66032258 + t * (132.13108234 + t * (-152.94239396 + t * 59.28637943))));
  const g = 0.09140261 + t * (2.19418839 + t * (4.84296658 + t * (-14.18503333 + t * (4.27729857 + t * 2.82956604))));
  const b = 0.1066733 + t * (12.64194608 + t * (-60.58204836 + t * (110.36276771 + t * (-89.90310912 + t * 27.34824973))));
  return [clamp01(r), clamp01(g), clamp01(b)];
}

export const WATER_BLUE = [0.16, 0.46, 0.86];

// Slow water deep blue, fast water white like foam.
const ocean = ramp([
  [0.0, 0.05, 0.16, 0.48],
  [0.35, 0.12, 0.42, 0.85],
  [0.7, 0.35, 0.80, 0.95],
  [1.0, 0.95, 0.98, 1.0],
]);

// Turbo without its darkest ends (near black at either end reads as a hole in the fluid).
const turboBright = (t) => turbo(0.07 + 0.85 * clamp01(t));

export const COLORMAPS = {
  speed: ocean,
  density: turboBright,
  pressure: turboBright,
  plain: () => WATER_BLUE,
};

/** The mode's table: Uint8Array of 256 x RGBA. */
export function lut(mode) {
  const f = COLORMAPS[mode] ?? COLORMAPS.plain;
  const out = new Uint8Array(256 * 4);
  for (let i = 0; i < 256; i++) {
    const [r, g, b] = f(i / 255);
    out.set([Math.round(r * 255), Math.round(g * 255), Math.round(b * 255), 255], 4 * i);
  }
  return out;
}

/** A CSS linear-gradient() of the mode's colormap, for the legend. */
export function cssGradient(mode) {
  const f = COLORMAPS[mode] ?? COLORMAPS.plain;
  const stops = [];
  for (let i = 0; i <= 10; i++) {
    const [r, g, b] = f(i / 10).map((v) => Math.round(v * 255));
    stops.push(`rgb(${r},${g},${b}) ${i * 10}%`);
  }
  return `linear-gradient(to right, ${stops.join(', ')})`;
}
