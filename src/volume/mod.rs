//! The base volume: a small periodic voxel grid of a translucent material.
//!
//! Frame (PHYSICS.md): x, y along the reference plane, z up and out of the
//! material. Voxel `(i, j, k)` with `k = 0` the bottom layer; the reference
//! plane is the top face `z = nz * h`. The volume is periodic in x and y. Each
//! voxel is a homogeneous cube (piecewise-constant medium, no interpolation):
//! `sigma_t` (RGB, 1/mm), albedo (RGB, in [0, 1]) and a Henyey-Greenstein `g`.
//! Empty voxels (`sigma_t = 0`) above the material form the mesostructure.

pub mod format;
pub mod mitsuba;
pub mod presets;

use crate::Rgb;

/// Largest accepted number of voxels along one axis.
pub const MAX_DIM: usize = 1024;
/// Largest accepted total voxel count (64 Mi voxels, about 1.8 GB in memory).
pub const MAX_VOXELS: usize = 1 << 26;
/// Largest accepted extinction coefficient, 1/mm (a voxel of 1 um would still
/// be 1000 mean free paths thick: anything above this is a unit mistake).
pub const MAX_SIGMA_T: f32 = 1.0e6;
/// Accepted voxel sizes, mm.
pub const VOXEL_SIZE_RANGE: (f64, f64) = (1.0e-4, 1.0e3);

/// Errors in a base volume's contents; each names the voxel, field and rule.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum VolumeError {
    /// A dimension is zero or larger than [`MAX_DIM`], or the total is over [`MAX_VOXELS`].
    #[error("volume dimensions {nx} x {ny} x {nz} are not allowed: {rule}")]
    Dimensions {
        /// Voxels along x.
        nx: usize,
        /// Voxels along y.
        ny: usize,
        /// Voxels along z.
        nz: usize,
        /// The rule that was broken.
        rule: String,
    },
    /// The voxel size is not finite or outside [`VOXEL_SIZE_RANGE`].
    #[error("voxel size {0} mm is not allowed: it must be finite and within [1e-4, 1e3] mm")]
    VoxelSize(f64),
    /// A per-voxel array has the wrong length.
    #[error("field {field} has {got} entries, expected {expected}")]
    Length {
        /// The field's name.
        field: &'static str,
        /// Entries found.
        got: usize,
        /// Entries expected (the voxel count).
        expected: usize,
    },
    /// A voxel value breaks a rule.
    #[error("voxel ({i}, {j}, {k}) field {field}{channel}: value {value} breaks the rule: {rule}")]
    Value {
        /// Voxel index along x.
        i: usize,
        /// Voxel index along y.
        j: usize,
        /// Voxel index along z.
        k: usize,
        /// The field's name (`sigma_t`, `albedo`, `g`).
        field: &'static str,
        /// The channel, as `[0]`..`[2]`, or empty for scalar fields.
        channel: String,
        /// The offending value.
        value: f32,
        /// The rule that was broken.
        rule: &'static str,
    },
}

/// One voxel's optical properties.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Voxel {
    /// Extinction coefficient per channel, 1/mm.
    pub sigma_t: Rgb,
    /// Single-scattering albedo per channel, unitless in [0, 1].
    pub albedo: Rgb,
    /// Henyey-Greenstein asymmetry, in (-1, 1).
    pub g: f32,
}

impl Voxel {
    /// An empty voxel (vacuum): part of the mesostructure.
    pub const EMPTY: Voxel = Voxel { sigma_t: [0.0; 3], albedo: [0.0; 3], g: 0.0 };
}

/// A base volume: `nx * ny * nz` voxels of size `voxel_size` mm, periodic in x, y.
///
/// Arrays are indexed `(k * ny + j) * nx + i` (x fastest).
#[derive(Clone, Debug, PartialEq)]
pub struct BaseVolume {
    /// Voxels along x, y, z.
    pub dims: [usize; 3],
    /// Edge length of a (cubic) voxel, mm.
    pub voxel_size: f64,
    /// Extinction coefficient per voxel and channel, 1/mm.
    pub sigma_t: Vec<Rgb>,
    /// Single-scattering albedo per voxel and channel.
    pub albedo: Vec<Rgb>,
    /// Henyey-Greenstein asymmetry per voxel.
    pub g: Vec<f32>,
}

impl BaseVolume {
    /// A volume of the given size filled with one voxel value (not validated).
    pub fn filled(dims: [usize; 3], voxel_size: f64, v: Voxel) -> BaseVolume {
        let n = dims[0] * dims[1] * dims[2];
        BaseVolume { dims, voxel_size, sigma_t: vec![v.sigma_t; n], albedo: vec![v.albedo; n], g: vec![v.g; n] }
    }

    /// Number of voxels.
    pub fn len(&self) -> usize {
        self.dims[0] * self.dims[1] * self.dims[2]
    }

    /// True when the volume has no voxels (never true for a validated volume).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Linear index of voxel `(i, j, k)`.
    #[inline]
    pub fn index(&self, i: usize, j: usize, k: usize) -> usize {
        (k * self.dims[1] + j) * self.dims[0] + i
    }

    /// The voxel at `(i, j, k)`.
    #[inline]
    pub fn voxel(&self, i: usize, j: usize, k: usize) -> Voxel {
        let n = self.index(i, j, k);
        Voxel { sigma_t: self.sigma_t[n], albedo: self.albedo[n], g: self.g[n] }
    }

    /// Sets the voxel at `(i, j, k)`.
    pub fn set(&mut self, i: usize, j: usize, k: usize, v: Voxel) {
        let n = self.index(i, j, k);
        self.sigma_t[n] = v.sigma_t;
        self.albedo[n] = v.albedo;
        self.g[n] = v.g;
    }

    /// Tile size in x and y, mm (`nx * h`, `ny * h`).
    pub fn tile_size(&self) -> [f64; 2] {
        [self.dims[0] as f64 * self.voxel_size, self.dims[1] as f64 * self.voxel_size]
    }

    /// Thickness of the shell, mm (`nz * h`): the height of the reference plane.
    pub fn thickness(&self) -> f64 {
        self.dims[2] as f64 * self.voxel_size
    }

    /// Largest extinction coefficient per channel, 1/mm (a majorant).
    pub fn max_sigma_t(&self) -> Rgb {
        let mut m = [0.0f32; 3];
        for s in &self.sigma_t {
            for c in 0..3 {
                m[c] = m[c].max(s[c]);
            }
        }
        m
    }

    /// Checks dimensions, sizes and every voxel value; the error names the
    /// first offending voxel, field and rule.
    pub fn validate(&self) -> Result<(), VolumeError> {
        check_dims(self.dims)?;
        let h = self.voxel_size;
        if !h.is_finite() || h < VOXEL_SIZE_RANGE.0 || h > VOXEL_SIZE_RANGE.1 {
            return Err(VolumeError::VoxelSize(h));
        }
        let n = self.len();
        for (field, got) in [("sigma_t", self.sigma_t.len()), ("albedo", self.albedo.len()), ("g", self.g.len())] {
            if got != n {
                return Err(VolumeError::Length { field, got, expected: n });
            }
        }
        let [nx, ny, _] = self.dims;
        let at = |idx: usize| (idx % nx, (idx / nx) % ny, idx / (nx * ny));
        let bad = |idx: usize, field: &'static str, c: Option<usize>, value: f32, rule: &'static str| {
            let (i, j, k) = at(idx);
            VolumeError::Value { i, j, k, field, channel: c.map(|c| format!("[{c}]")).unwrap_or_default(), value, rule }
        };
        for idx in 0..n {
            for c in 0..3 {
                let s = self.sigma_t[idx][c];
                if !s.is_finite() {
                    return Err(bad(idx, "sigma_t", Some(c), s, "must be finite"));
                }
                if s < 0.0 {
                    return Err(bad(idx, "sigma_t", Some(c), s, "must be >= 0"));
                }
                if s > MAX_SIGMA_T {
                    return Err(bad(idx, "sigma_t", Some(c), s, "must be <= 1e6 /mm (check the units: 1/mm)"));
                }
                let a = self.albedo[idx][c];
                if !a.is_finite() {
                    return Err(bad(idx, "albedo", Some(c), a, "must be finite"));
                }
                if !(0.0..=1.0).contains(&a) {
                    return Err(bad(idx, "albedo", Some(c), a, "must be within [0, 1]"));
                }
            }
            let g = self.g[idx];
            if !g.is_finite() {
                return Err(bad(idx, "g", None, g, "must be finite"));
            }
            if g.abs() >= 1.0 {
                return Err(bad(idx, "g", None, g, "|g| must be < 1"));
            }
        }
        Ok(())
    }
}

/// Checks a volume's dimensions against [`MAX_DIM`] and [`MAX_VOXELS`]
/// (callers use it before allocating for a file's header).
pub fn check_dims(dims: [usize; 3]) -> Result<(), VolumeError> {
    let [nx, ny, nz] = dims;
    let err = |rule: &str| Err(VolumeError::Dimensions { nx, ny, nz, rule: rule.to_string() });
    if nx == 0 || ny == 0 || nz == 0 {
        return err("every dimension must be at least 1");
    }
    if nx > MAX_DIM || ny > MAX_DIM || nz > MAX_DIM {
        return err("every dimension must be at most 1024");
    }
    if nx.saturating_mul(ny).saturating_mul(nz) > MAX_VOXELS {
        return err("at most 2^26 voxels in all");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn slab() -> BaseVolume {
        BaseVolume::filled([4, 3, 2], 0.1, Voxel { sigma_t: [1.0, 2.0, 3.0], albedo: [0.5; 3], g: 0.2 })
    }

    #[test]
    fn index_is_x_fastest() {
        let v = slab();
        assert_eq!(v.index(1, 0, 0), 1);
        assert_eq!(v.index(0, 1, 0), 4);
        assert_eq!(v.index(0, 0, 1), 12);
        assert_eq!(v.tile_size(), [0.4, 0.30000000000000004]);
    }

    #[test]
    fn each_rule_names_voxel_field_and_rule() {
        assert!(slab().validate().is_ok());
        let mut v = slab();
        let n = v.index(3, 2, 1);
        v.sigma_t[n][1] = f32::NAN;
        let e = v.validate().unwrap_err();
        assert!(matches!(e, VolumeError::Value { i: 3, j: 2, k: 1, field: "sigma_t", .. }), "{e}");
        assert!(e.to_string().contains("[1]") && e.to_string().contains("finite"), "{e}");
        let mut v = slab();
        v.sigma_t[0][0] = -1.0;
        assert!(v.validate().unwrap_err().to_string().contains(">= 0"));
        let mut v = slab();
        v.albedo[5][2] = 1.5;
        assert!(v.validate().unwrap_err().to_string().contains("[0, 1]"));
        let mut v = slab();
        v.g[7] = 1.0;
        assert!(v.validate().unwrap_err().to_string().contains("|g| must be < 1"));
        let mut v = slab();
        v.voxel_size = 0.0;
        assert_eq!(v.validate(), Err(VolumeError::VoxelSize(0.0)));
        let mut v = slab();
        v.g.pop();
        assert!(matches!(v.validate(), Err(VolumeError::Length { field: "g", .. })));
        assert!(check_dims([0, 1, 1]).is_err());
        assert!(check_dims([2048, 1, 1]).is_err());
        assert!(check_dims([1024, 1024, 1024]).is_err());
    }
}
