// The panel's "fluid" presets: what each one sets, per solver, through set_params. Every
// value has its source or its reason beside it. The real fluids' properties are at 20 °C.
//
// Only the ratio of viscosity to density (the kinematic viscosity) changes how a fluid of
// one density moves; rest_density is sent with particle_mass scaled by the same factor
// (panel.js, coupled()), so a denser preset is the same volume of a heavier fluid, not a
// compressed one. At the particle counts of a live view (1e3 to 1e5 particles, spacings of
// a few cm) no solver can run water's real viscosity (1e-3 Pa s) as a physical viscosity:
// the explicit WCSPH needs about 2 Pa s to stay stable (params.py, viscosity's help), PBF
// and FLIP have no viscosity in Pa s at all. So each solver gets its own equivalent, in the
// real fluids' order (water < oil < honey), and says so in the reason.

/** The presets in the order the panel lists them. */
export const FLUID_NAMES = ['water', 'oil', 'honey'];

/** A preset's values that match none of the presets: the choice shows this. */
export const CUSTOM = 'custom';

/**
 * name -> {label, density, viscosity (the real fluid's, Pa s, for the help text), source,
 * solvers: {solver: {param: value}}, why: {solver: reason}}.
 */
export const FLUID_PRESETS = {
  water: {
    // 998.2 kg/m^3 and 1.002e-3 Pa s at 20 °C (CRC Handbook of Chemistry and Physics,
    // "Properties of water"); the scenes use 1000 kg/m^3, kept so that water is the scenes'
    // own fluid.
    density: 1000,
    viscosity: 1.0e-3,
    source: 'CRC Handbook: 998 kg/m³, 1.0 mPa s at 20 °C (the scenes use 1000 kg/m³)',
    solvers: {
      pbf: { rest_density: 1000, xsph_c: 0.05 },
      wcsph: { rest_density: 1000, viscosity: 2.0 },
      flip: { rest_density: 1000, flip_transfer: 'apic' },
      accurate: { rest_density: 1000, viscosity_model: 'artificial', artificial_alpha: 0.02 },
    },
    why: {
      pbf: 'xsph_c 0.05: the scenes\' value, the least XSPH smoothing that keeps the surface calm',
      wcsph: 'viscosity 2 Pa s: the least the explicit WCSPH runs stably at these resolutions '
        + '(a resting pool at 0.5 Pa s grew unstable)',
      flip: 'APIC transfer: the least numerical viscosity the FLIP solver has',
      accurate: 'artificial viscosity, alpha 0.02: the validation cases\' water (Monaghan 1992)',
    },
  },
  oil: {
    // olive oil: about 911 kg/m^3 and 84 mPa s at 20 °C, the values commonly tabulated
    // (handbook tables of liquid viscosities list 84 mPa s; natural oils vary by a few %)
    density: 911,
    viscosity: 0.084,
    source: 'olive oil: about 911 kg/m³, 84 mPa s at 20 °C (tabulated values)',
    solvers: {
      pbf: { rest_density: 911, xsph_c: 0.2 },
      wcsph: { rest_density: 911, viscosity: 4.0 },
      flip: { rest_density: 911, flip_transfer: 'flip', flip_blend: 0.5 },
      accurate: { rest_density: 911, viscosity_model: 'laminar', viscosity: 0.084 },
    },
    why: {
      pbf: 'xsph_c 0.2: between water\'s 0.05 and honey\'s 0.5, by eye (XSPH has no unit)',
      wcsph: 'viscosity 4 Pa s: twice the stable floor that stands for water (the real 84 mPa s '
        + 'is below that floor)',
      flip: 'FLIP transfer at blend 0.5: half PIC, whose grid averaging is viscous',
      accurate: 'laminar viscosity at the real 84 mPa s (Morris et al. 1997)',
    },
  },
  honey: {
    // honey: 1420 kg/m^3; 10 Pa s at 20 °C, the middle of the measured 2 to 20 Pa s that
    // water content (17-20 %) spans (Yanniotis, Skaltsi & Karaburnioti 2006, J. Food Eng.
    // 72:372; density from the same range of samples, 1.40-1.44 g/cm^3)
    density: 1420,
    viscosity: 10,
    source: 'honey: 1420 kg/m³, about 10 Pa s at 20 °C (Yanniotis et al. 2006: 2-20 Pa s)',
    solvers: {
      pbf: { rest_density: 1420, xsph_c: 0.5 },
      wcsph: { rest_density: 1420, viscosity: 10 },
      flip: { rest_density: 1420, flip_transfer: 'flip', flip_blend: 0 },
      accurate: { rest_density: 1420, viscosity_model: 'laminar', viscosity: 10 },
    },
    why: {
      pbf: 'xsph_c 0.5: the top of its range (each step blends half way to the neighbours)',
      wcsph: 'viscosity 10 Pa s: the real value',
      flip: 'pure PIC (blend 0): the grid\'s averaging at its most viscous',
      accurate: 'laminar viscosity at the real 10 Pa s',
    },
  },
};

/** The values `name` sets for `solver` ({} when the preset has none for it). */
export function presetValues(name, solver) {
  return FLUID_PRESETS[name]?.solvers[solver] ?? {};
}

const close = (a, b) => (typeof a === 'number' && typeof b === 'number'
  ? Math.abs(a - b) <= 1e-9 * Math.max(1, Math.abs(a), Math.abs(b)) : a === b);

/** The preset whose values for `solver` are all those in `params`, or CUSTOM. */
export function matchPreset(params, solver) {
  for (const name of FLUID_NAMES) {
    const values = presetValues(name, solver);
    const keys = Object.keys(values);
    if (keys.length && keys.every((k) => close(params?.[k], values[k]))) return name;
  }
  return CUSTOM;
}

/** A preset's tooltip: the real fluid, then what it sets for `solver` and why. */
export function presetHelp(name, solver) {
  const p = FLUID_PRESETS[name];
  if (!p) return 'Your own values (no preset matches them)';
  const set = Object.entries(presetValues(name, solver)).map(([k, v]) => `${k} = ${v}`).join(', ');
  return `${name}: ${p.source}.\nFor ${solver}: ${set}; ${p.why[solver] ?? ''}`;
}
