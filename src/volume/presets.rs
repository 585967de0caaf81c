//! Procedural presets: base volumes made in code from a seed, and the measured
//! material table of PHYSICS.md (Jensen et al. 2001).
//!
//! Every preset is deterministic for its seed and periodic in x and y: all
//! patterns come from [`TileNoise`], value noise on an integer lattice wrapped
//! modulo the tile's period, and from sinusoids with integer frequencies over
//! the tile, so a tile meets its neighbours without seams. Patterns are laid
//! out in voxels (a different `voxel_size_mm` scales them); optical
//! coefficients are physical (1/mm).
//!
//! Where the table gives a reduced `sigma_s'`, a volume with anisotropy `g`
//! uses `sigma_s = sigma_s' / (1 - g)`, `sigma_t = sigma_s + sigma_a` and
//! albedo `sigma_s / sigma_t` (PHYSICS.md, "Dipole diffusion").

use super::{BaseVolume, VOXEL_SIZE_RANGE, VolumeError, Voxel, check_dims};
use crate::Rgb;
use serde::{Deserialize, Serialize};

/// A preset and its parameters, as JSON: `{"name": "jade", "seed": 1}`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "name", rename_all = "snake_case", deny_unknown_fields)]
pub enum PresetSpec {
    /// Jade-like material with veins and a bumpy mesostructure top.
    Jade {
        /// Seed of the procedural pattern.
        #[serde(default)]
        seed: u64,
        /// Voxels along x, y, z (default 64 x 64 x 16).
        #[serde(default)]
        dims: Option<[usize; 3]>,
        /// Voxel edge, mm (default 0.05).
        #[serde(default)]
        voxel_size_mm: Option<f64>,
    },
    /// Skin-like layers.
    Skin {
        /// Seed of the procedural pattern.
        #[serde(default)]
        seed: u64,
        /// Voxels along x, y, z (default 64 x 64 x 16).
        #[serde(default)]
        dims: Option<[usize; 3]>,
        /// Voxel edge, mm (default 0.05).
        #[serde(default)]
        voxel_size_mm: Option<f64>,
    },
    /// A homogeneous slab of a measured material (PHYSICS.md table).
    Homogeneous {
        /// Material name from the measured table, e.g. "skin1".
        material: String,
        /// Henyey-Greenstein g (sigma_s = sigma_s' / (1 - g)).
        #[serde(default)]
        g: f32,
        /// Voxels along x, y, z (default 16 x 16 x 16).
        #[serde(default)]
        dims: Option<[usize; 3]>,
        /// Voxel edge, mm (default 0.05).
        #[serde(default)]
        voxel_size_mm: Option<f64>,
    },
}

/// One row of the measured table (Jensen et al. 2001, as in pbrt).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Measured {
    /// The material's name, e.g. `"marble"`.
    pub name: &'static str,
    /// Reduced scattering coefficient `sigma_s'` per channel, 1/mm.
    pub sigma_s_prime: [f32; 3],
    /// Absorption coefficient per channel, 1/mm.
    pub sigma_a: [f32; 3],
    /// Relative index of refraction (for the dielectric-top option).
    pub eta: f32,
}

const fn m(name: &'static str, sigma_s_prime: [f32; 3], sigma_a: [f32; 3], eta: f32) -> Measured {
    Measured { name, sigma_s_prime, sigma_a, eta }
}

/// The measured table of PHYSICS.md.
pub const MEASURED: [Measured; 12] = [
    m("apple", [2.29, 2.39, 1.97], [0.0030, 0.0034, 0.046], 1.3),
    m("chicken1", [0.15, 0.21, 0.38], [0.015, 0.077, 0.19], 1.3),
    m("chicken2", [0.19, 0.25, 0.32], [0.018, 0.088, 0.20], 1.3),
    m("cream", [7.38, 5.47, 3.15], [0.0002, 0.0028, 0.0163], 1.3),
    m("ketchup", [0.18, 0.07, 0.03], [0.061, 0.97, 1.45], 1.3),
    m("marble", [2.19, 2.62, 3.00], [0.0021, 0.0041, 0.0071], 1.5),
    m("potato", [0.68, 0.70, 0.55], [0.0024, 0.0090, 0.12], 1.3),
    m("skimmilk", [0.70, 1.22, 1.90], [0.0014, 0.0025, 0.0142], 1.3),
    m("skin1", [0.74, 0.88, 1.01], [0.032, 0.17, 0.48], 1.3),
    m("skin2", [1.09, 1.59, 1.79], [0.013, 0.070, 0.145], 1.3),
    m("spectralon", [11.6, 20.4, 14.9], [0.0, 0.0, 0.0], 1.3),
    m("wholemilk", [2.55, 3.21, 3.77], [0.0011, 0.0024, 0.014], 1.3),
];

/// The measured material called `name` (exact, lower case), if any.
pub fn measured(name: &str) -> Option<&'static Measured> {
    MEASURED.iter().find(|m| m.name == name)
}

impl Measured {
    /// The voxel of this material for a Monte Carlo medium with anisotropy `g`:
    /// `sigma_s = sigma_s' / (1 - g)`, `sigma_t = sigma_s + sigma_a`,
    /// albedo `sigma_s / sigma_t`.
    pub fn voxel(&self, g: f32) -> Voxel {
        from_reduced(self.sigma_s_prime, self.sigma_a, g)
    }
}

/// A voxel from reduced scattering and absorption (1/mm) and anisotropy `g`.
fn from_reduced(sigma_s_prime: Rgb, sigma_a: Rgb, g: f32) -> Voxel {
    let mut v = Voxel { sigma_t: [0.0; 3], albedo: [0.0; 3], g };
    for c in 0..3 {
        let s = sigma_s_prime[c] / (1.0 - g);
        v.sigma_t[c] = s + sigma_a[c];
        v.albedo[c] = if v.sigma_t[c] > 0.0 { s / v.sigma_t[c] } else { 0.0 };
    }
    v
}

/// Errors building a preset.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PresetError {
    /// The material is not in the measured table.
    #[error("unknown material {name:?}; known materials: {known}")]
    UnknownMaterial {
        /// The name asked for.
        name: String,
        /// The known names, comma-separated.
        known: String,
    },
    /// The dimensions are not allowed.
    #[error("preset dimensions: {0}")]
    Dims(VolumeError),
    /// The voxel size is not finite or outside [`VOXEL_SIZE_RANGE`].
    #[error("preset voxel size {0} mm is not allowed: it must be finite and within [1e-4, 1e3] mm")]
    VoxelSize(f64),
    /// The Henyey-Greenstein `g` is not finite or `|g| >= 1`.
    #[error("preset g = {0} is not allowed: |g| must be < 1")]
    G(f32),
    /// The built volume does not validate (a bug in the preset).
    #[error("preset produced an invalid volume: {0}")]
    Invalid(VolumeError),
}

/// Default dimensions of the jade and skin presets (3.2 x 3.2 x 0.8 mm at 0.05 mm).
pub const LAYERED_DIMS: [usize; 3] = [64, 64, 16];
/// Default dimensions of the homogeneous preset.
pub const HOMOGENEOUS_DIMS: [usize; 3] = [16, 16, 16];
/// Default voxel edge of every preset, mm.
pub const DEFAULT_VOXEL_MM: f64 = 0.05;

impl PresetSpec {
    /// A measured material that suits as the core under this shell: jade
    /// `"marble"`, skin `"skin1"`, homogeneous its own material (or `"marble"`
    /// if the name is unknown, which [`build`] refuses anyway).
    pub fn default_core(&self) -> &'static str {
        match self {
            PresetSpec::Jade { .. } => "marble",
            PresetSpec::Skin { .. } => "skin1",
            PresetSpec::Homogeneous { material, .. } => measured(material).map_or("marble", |m| m.name),
        }
    }

    /// The dimensions the preset builds, defaults filled in.
    pub fn dims(&self) -> [usize; 3] {
        match self {
            PresetSpec::Jade { dims, .. } | PresetSpec::Skin { dims, .. } => dims.unwrap_or(LAYERED_DIMS),
            PresetSpec::Homogeneous { dims, .. } => dims.unwrap_or(HOMOGENEOUS_DIMS),
        }
    }

    /// The voxel edge the preset builds, mm, default filled in.
    pub fn voxel_size_mm(&self) -> f64 {
        match self {
            PresetSpec::Jade { voxel_size_mm, .. }
            | PresetSpec::Skin { voxel_size_mm, .. }
            | PresetSpec::Homogeneous { voxel_size_mm, .. } => voxel_size_mm.unwrap_or(DEFAULT_VOXEL_MM),
        }
    }
}

/// SplitMix64: a small, well-mixed 64-bit hash (Steele, Lea, Flood 2014).
pub fn splitmix64(x: u64) -> u64 {
    let mut z = x.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Seeded fractal gradient (Perlin) noise, periodic in x and y.
///
/// Each lattice point's gradient is picked by a hash of the seed, the octave
/// and the point with x and y wrapped modulo the period, and blended with
/// Perlin's quintic fade. Octave `o` has lattice spacing `2^-o` and period
/// `2^o` times the base in lattice units (plus a constant seeded shift), so
/// the sum repeats exactly every `period` lattice units in x and y. z is not
/// periodic. Values lie in [-1, 1].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TileNoise {
    seed: u64,
    period: [u32; 2],
    octaves: u32,
}

impl TileNoise {
    /// Noise with `period` lattice cells in x and y (each at least 1, at most
    /// 2^16) and `octaves` octaves (1 to 8) of gain 1/2.
    pub fn new(seed: u64, period: [u32; 2], octaves: u32) -> TileNoise {
        TileNoise { seed: splitmix64(seed), period: period.map(|p| p.clamp(1, 1 << 16)), octaves: octaves.clamp(1, 8) }
    }

    /// The period in x and y, lattice units.
    pub fn period(&self) -> [u32; 2] {
        self.period
    }

    /// The hash of lattice point `(ix, iy, iz)` of octave `o`, x and y wrapped.
    fn hash(&self, o: u32, ix: i64, iy: i64, iz: i64) -> u64 {
        let wx = ix.rem_euclid(i64::from(self.period[0]) << o) as u64;
        let wy = iy.rem_euclid(i64::from(self.period[1]) << o) as u64;
        let h = splitmix64(self.seed ^ u64::from(o).wrapping_mul(0xD1B5_4A32_D192_ED03));
        splitmix64(splitmix64(splitmix64(h ^ wx) ^ wy) ^ iz as u64)
    }

    /// Perlin's gradient (one of the 12 cube-edge directions) at a lattice
    /// point, dotted with the offset `f` from it.
    fn grad(h: u64, f: [f64; 3]) -> f64 {
        let [x, y, z] = f;
        let h = h & 15;
        let u = if h < 8 { x } else { y };
        let v = if h < 4 {
            y
        } else if h == 12 || h == 14 {
            x
        } else {
            z
        };
        (if h & 1 == 0 { u } else { -u }) + (if h & 2 == 0 { v } else { -v })
    }

    /// One octave of gradient noise at octave lattice coordinates `p`.
    fn octave(&self, o: u32, p: [f64; 3]) -> f64 {
        let fade = |t: f64| t * t * t * (t * (t * 6.0 - 15.0) + 10.0);
        let base = p.map(|v| v.floor());
        let f = [0, 1, 2].map(|a| p[a] - base[a]);
        let w = f.map(fade);
        let b = base.map(|v| v as i64);
        let mut sum = 0.0;
        for corner in 0..8 {
            let d = [corner & 1, (corner >> 1) & 1, corner >> 2];
            let mut weight = 1.0;
            for a in 0..3 {
                weight *= if d[a] == 1 { w[a] } else { 1.0 - w[a] };
            }
            let at = [0, 1, 2].map(|a| b[a].wrapping_add(d[a] as i64));
            let off = [0, 1, 2].map(|a| f[a] - d[a] as f64);
            sum += weight * Self::grad(self.hash(o, at[0], at[1], at[2]), off);
        }
        sum
    }

    /// The noise at lattice coordinates `(x, y, z)`, in [-1, 1]. Each octave
    /// is shifted by a seeded offset (which keeps the period), so that the
    /// octaves' lattice points, where gradient noise is zero, do not line up.
    pub fn eval(&self, x: f64, y: f64, z: f64) -> f64 {
        let (mut sum, mut norm, mut amp, mut freq) = (0.0, 0.0, 1.0, 1.0);
        for o in 0..self.octaves {
            let h = splitmix64(self.seed ^ 0xA076_1D64_78BD_642F ^ u64::from(o));
            let shift = [0, 21, 42].map(|s| ((h >> s) & 0xFFFF) as f64 / 65536.0);
            let p = [x * freq + shift[0], y * freq + shift[1], z * freq + shift[2]];
            sum += amp * self.octave(o, p);
            norm += amp;
            amp *= 0.5;
            freq *= 2.0;
        }
        (NOISE_GAIN * sum / norm).clamp(-1.0, 1.0)
    }
}

/// Scales the octave sum (raw standard deviation 0.26 with one octave, 0.18
/// with three) to about 0.4 and 0.27; the result is clamped to [-1, 1].
const NOISE_GAIN: f64 = 1.5;

/// A [`TileNoise`] laid over a volume's voxels: features of about `feature`
/// voxels, one period per tile in x and y.
struct Pattern {
    noise: TileNoise,
    scale: [f64; 3],
}

impl Pattern {
    fn new(seed: u64, salt: u64, dims: [usize; 3], feature: f64, octaves: u32) -> Pattern {
        let cells = |n: usize| ((n as f64 / feature).round() as u32).max(1);
        let period = [cells(dims[0]), cells(dims[1])];
        let noise = TileNoise::new(seed ^ splitmix64(salt), period, octaves);
        let scale = [period[0] as f64 / dims[0] as f64, period[1] as f64 / dims[1] as f64, 1.0 / feature];
        Pattern { noise, scale }
    }

    /// The pattern at the centre of voxel `(i, j, k)` (k may be fractional).
    fn at(&self, i: usize, j: usize, k: f64) -> f64 {
        let [sx, sy, sz] = self.scale;
        self.noise.eval((i as f64 + 0.5) * sx, (j as f64 + 0.5) * sy, k * sz)
    }
}

fn lerp_voxel(a: Voxel, b: Voxel, t: f32) -> Voxel {
    let l = |x: f32, y: f32| x + (y - x) * t;
    Voxel {
        sigma_t: [0, 1, 2].map(|c| l(a.sigma_t[c], b.sigma_t[c])),
        albedo: [0, 1, 2].map(|c| l(a.albedo[c], b.albedo[c]).clamp(0.0, 1.0)),
        g: l(a.g, b.g),
    }
}

/// Jade: body extinction, 1/mm (times 1 +- 0.3 cloudiness).
pub const JADE_SIGMA_T: f32 = 3.5;
/// Jade: body albedo (green highest); `1 - albedo` varies by +- 40 %.
pub const JADE_ALBEDO: Rgb = [0.90, 0.99, 0.93];
/// Jade: body Henyey-Greenstein g (+- 0.05).
pub const JADE_G: f32 = 0.3;
/// Jade: whitish veins (more scattering, nearly grey).
pub const JADE_WHITE_VEIN: Voxel = Voxel { sigma_t: [6.0; 3], albedo: [0.985, 0.99, 0.985], g: 0.2 };
/// Jade: dark green veins (more absorbing).
pub const JADE_DARK_VEIN: Voxel = Voxel { sigma_t: [5.0; 3], albedo: [0.70, 0.88, 0.76], g: 0.35 };
/// Jade: the bumpy top reaches this many voxel layers down (fewer if nz <= 4).
pub const JADE_MESO_LAYERS: usize = 4;

fn jade(seed: u64, dims: [usize; 3], h: f64) -> BaseVolume {
    let [nx, ny, nz] = dims;
    let cloud = Pattern::new(seed, 1, dims, 20.0, 3);
    let white = Pattern::new(seed, 2, dims, 24.0, 4);
    let dark = Pattern::new(seed, 3, dims, 32.0, 4);
    let height = Pattern::new(seed, 4, dims, 12.0, 3);
    let layers = JADE_MESO_LAYERS.min(nz - 1) as f64;
    let mut v = BaseVolume::filled(dims, h, Voxel::EMPTY);
    for j in 0..ny {
        for i in 0..nx {
            let depth = layers * (0.5 + 0.75 * height.at(i, j, 0.0)).clamp(0.0, 1.0);
            for k in 0..nz {
                if k as f64 + 0.5 > nz as f64 - depth {
                    continue;
                }
                let kc = k as f64 + 0.5;
                let c = cloud.at(i, j, kc) as f32;
                let body = Voxel {
                    sigma_t: [JADE_SIGMA_T * (1.0 + 0.3 * c); 3],
                    albedo: JADE_ALBEDO.map(|a| 1.0 - (1.0 - a) * (1.0 + 0.4 * c)),
                    g: JADE_G + 0.05 * c,
                };
                let vein = |p: &Pattern, width: f64| (-(p.at(i, j, kc) / width).powi(2)).exp() as f32;
                let x = lerp_voxel(body, JADE_WHITE_VEIN, vein(&white, 0.05));
                v.set(i, j, k, lerp_voxel(x, JADE_DARK_VEIN, vein(&dark, 0.03)));
            }
        }
    }
    v
}

/// The table's skin1, the skin preset's dermis.
const SKIN1: Measured = MEASURED[8];

/// Skin: epidermis reduced scattering, 1/mm.
pub const EPIDERMIS_SIGMA_S_PRIME: Rgb = [1.5, 1.9, 2.3];
/// Skin: epidermis absorption (melanin, brown: blue highest), 1/mm, +- 35 %.
pub const EPIDERMIS_SIGMA_A: Rgb = [0.4, 0.9, 1.8];
/// Skin: epidermis thickness below the wrinkled surface, voxels.
pub const EPIDERMIS_VOXELS: f64 = 2.0;
/// Skin: Henyey-Greenstein g of both layers (the dermis is skin1 of the table,
/// its absorption varied +- 25 % by blood perfusion).
pub const SKIN_G: f32 = 0.8;

fn skin(seed: u64, dims: [usize; 3], h: f64) -> BaseVolume {
    let [nx, ny, nz] = dims;
    let warp = Pattern::new(seed, 11, dims, 24.0, 2);
    let fine = Pattern::new(seed, 12, dims, 6.0, 2);
    let melanin = Pattern::new(seed, 13, dims, 10.0, 3);
    let blood = Pattern::new(seed, 14, dims, 16.0, 3);
    // Two families of wrinkles: integer wave vectors over the tile, seeded phases.
    let r = splitmix64(seed ^ 0x5EED_5EED);
    let waves: Vec<(f64, f64, f64)> = (0..2u64)
        .map(|n| {
            let r = splitmix64(r ^ n);
            let a = 1 + (r % 3) as i64;
            let b = ((r >> 8) % 7) as i64 - 3;
            let phase = (r >> 11) as f64 / (1u64 << 53) as f64 * std::f64::consts::TAU;
            (a as f64, b as f64, phase)
        })
        .collect();
    let mut v = BaseVolume::filled(dims, h, Voxel::EMPTY);
    for j in 0..ny {
        for i in 0..nx {
            let (u, w) = ((i as f64 + 0.5) / nx as f64, (j as f64 + 0.5) / ny as f64);
            let groove = waves
                .iter()
                .map(|&(a, b, phase)| {
                    let s = (std::f64::consts::TAU * (a * u + b * w) + phase + 1.5 * warp.at(i, j, 0.0)).sin();
                    s.max(0.0).powi(8)
                })
                .fold(0.0, f64::max);
            let rough = 0.5 + 0.5 * fine.at(i, j, 0.0);
            let depth = (0.25 + 0.5 * rough + 1.75 * groove).min(nz as f64 - 1.0);
            let surface = nz as f64 - depth;
            for k in 0..nz {
                let kc = k as f64 + 0.5;
                if kc > surface {
                    continue;
                }
                let voxel = if surface - kc < EPIDERMIS_VOXELS {
                    let f = (1.0 + 0.35 * melanin.at(i, j, kc)) as f32;
                    from_reduced(EPIDERMIS_SIGMA_S_PRIME, EPIDERMIS_SIGMA_A.map(|a| a * f), SKIN_G)
                } else {
                    let f = (1.0 + 0.25 * blood.at(i, j, kc)) as f32;
                    from_reduced(SKIN1.sigma_s_prime, SKIN1.sigma_a.map(|a| a * f), SKIN_G)
                };
                v.set(i, j, k, voxel);
            }
        }
    }
    v
}

/// Builds a preset's base volume, validated.
pub fn build(spec: &PresetSpec) -> Result<BaseVolume, PresetError> {
    let dims = spec.dims();
    check_dims(dims).map_err(PresetError::Dims)?;
    let h = spec.voxel_size_mm();
    if !h.is_finite() || h < VOXEL_SIZE_RANGE.0 || h > VOXEL_SIZE_RANGE.1 {
        return Err(PresetError::VoxelSize(h));
    }
    let v = match spec {
        PresetSpec::Jade { seed, .. } => jade(*seed, dims, h),
        PresetSpec::Skin { seed, .. } => skin(*seed, dims, h),
        PresetSpec::Homogeneous { material, g, .. } => {
            let m = measured(material).ok_or_else(|| PresetError::UnknownMaterial {
                name: material.clone(),
                known: MEASURED.iter().map(|m| m.name).collect::<Vec<_>>().join(", "),
            })?;
            if !g.is_finite() || g.abs() >= 1.0 {
                return Err(PresetError::G(*g));
            }
            BaseVolume::filled(dims, h, m.voxel(*g))
        }
    };
    v.validate().map_err(PresetError::Invalid)?;
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn splitmix64_matches_the_reference_sequence() {
        // First outputs of the reference generator seeded with 0 (state += golden gamma).
        assert_eq!(splitmix64(0), 0xE220_A839_7B1D_CDAF);
        assert_eq!(splitmix64(0x9E37_79B9_7F4A_7C15), 0x6E78_9E6A_A1B9_65F4);
    }

    #[test]
    fn noise_is_bounded_varied_smooth_and_seeded() {
        let n = TileNoise::new(7, [4, 3], 3);
        let at = |s: usize| [s as f64 * 0.137, s as f64 * 0.071, s as f64 * 0.05];
        let vals: Vec<f64> = (0..2000).map(at).map(|[x, y, z]| n.eval(x, y, z)).collect();
        assert!(vals.iter().all(|v| (-1.0..=1.0).contains(v)));
        let mean = vals.iter().sum::<f64>() / vals.len() as f64;
        let sd = (vals.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / vals.len() as f64).sqrt();
        assert!(mean.abs() < 0.1 && (0.2..0.5).contains(&sd), "mean {mean}, sd {sd}");
        // Continuous: a step of 1e-4 lattice units changes little.
        for [x, y, z] in (0..50).map(at) {
            assert!((n.eval(x + 1e-4, y, z) - n.eval(x, y, z)).abs() < 1e-2);
        }
        // The octave shifts keep lattice points from being zeros of the sum.
        assert!(n.eval(0.0, 0.0, 0.0).abs() > 1e-6);
        // Wrapping works for negative coordinates too.
        assert!((n.eval(-2.3, 1.0, 0.5) - n.eval(1.7, 4.0, 0.5)).abs() < 1e-12);
        assert_ne!(TileNoise::new(8, [4, 3], 3).eval(2.1, 1.0, 3.0), n.eval(2.1, 1.0, 3.0));
        assert_eq!(TileNoise::new(7, [0, 3], 0).period(), [1, 3]);
        // Out-of-range input must not panic: NaN gives NaN, huge values saturate.
        assert!(n.eval(f64::NAN, 0.0, 0.0).is_nan());
        assert!(n.eval(1e300, -1e300, 1e300).is_finite());
        let v = n.eval(f64::MAX, f64::INFINITY, 0.0);
        assert!(v.is_nan() || (-1.0..=1.0).contains(&v), "{v}");
    }

    #[test]
    fn from_reduced_follows_the_table_formulas() {
        let v = measured("marble").unwrap().voxel(0.0);
        assert!((v.sigma_t[0] - (2.19 + 0.0021)).abs() < 1e-6);
        assert!((v.albedo[2] - 3.0 / 3.0071).abs() < 1e-6);
        let s = measured("spectralon").unwrap().voxel(0.9);
        assert_eq!(s.albedo, [1.0; 3]);
        assert!((s.sigma_t[1] - 204.0).abs() < 1e-3);
        assert!(measured("Marble").is_none());
        assert_eq!(SKIN1.name, "skin1");
    }
}
