//! Import of Mitsuba `.vol` grids (PHYSICS.md, "Mitsuba's .vol grid format").
//!
//! Layout, little-endian: bytes `V O L`, a version byte (3), i32 encoding
//! (1 = float32, the only one read), i32 `xres`, `yres`, `zres`, `channels`,
//! six f32 for the bounding box (`xmin, ymin, zmin, xmax, ymax, zmax`), then
//! `xres * yres * zres * channels` f32 indexed
//! `((z * yres + y) * xres + x) * channels + c`. That is 48 header bytes.
//!
//! A volume comes as two grids, `sigma_t` and albedo, with 1 or 3 channels
//! each (1 channel is broadcast to RGB). The format carries no units: grid
//! values are read as 1/mm (times [`Import::density_scale`]) and bounding-box
//! coordinates as mm. Grid x, y, z map to voxel i, j, k (z up, `z = 0` the
//! bottom layer), so the grid order is exactly [`BaseVolume::index`]. Each
//! value becomes one homogeneous voxel (no interpolation), and the voxel size
//! is extent / res by default (Mitsuba 3's cell-centred convention; Mitsuba
//! 0.6 files, which used extent / (res - 1), need [`Import::voxel_size_mm`]).

use super::{BaseVolume, VolumeError, check_dims};

/// Bytes before a grid's data.
pub const HEADER_BYTES: usize = 48;
/// Largest relative difference between axes' voxel sizes accepted as cubic.
pub const CUBIC_TOLERANCE: f64 = 1.0e-4;

/// Errors reading or importing Mitsuba grids; each names the rule broken.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum MitsubaError {
    /// The file does not start with `VOL`.
    #[error("not a Mitsuba .vol grid: the file must start with the bytes 'VOL' (found {0:?})")]
    BadMagic(Vec<u8>),
    /// The version byte is not 3.
    #[error("Mitsuba .vol version {0} is not supported: only version 3 is read")]
    Version(u8),
    /// The encoding is not 1 (float32).
    #[error("Mitsuba .vol encoding {0} is not supported: only 1 (float32) is read")]
    Encoding(i32),
    /// The channel count is not 1 or 3.
    #[error("a grid has {0} channels: only 1 (broadcast to RGB) or 3 are supported")]
    Channels(i64),
    /// A resolution is zero or negative.
    #[error("grid resolution {0:?} is not allowed: every axis must be at least 1")]
    Resolution([i64; 3]),
    /// The resolution is larger than a base volume may be.
    #[error("grid resolution is not allowed: {0}")]
    Dims(VolumeError),
    /// The file is shorter than its header says.
    #[error("grid is truncated: {what} needs {expected} bytes, found {found}")]
    Truncated {
        /// What was being read.
        what: &'static str,
        /// Bytes needed.
        expected: usize,
        /// Bytes present.
        found: usize,
    },
    /// The file is longer than its header says.
    #[error("grid has {found} bytes, but its header says exactly {expected}")]
    TrailingBytes {
        /// Bytes the header describes.
        expected: usize,
        /// Bytes present.
        found: usize,
    },
    /// An in-memory grid's data length does not match its resolution.
    #[error("grid data has {found} values, but resolution {res:?} x {channels} channels needs {expected}")]
    DataLength {
        /// The grid's resolution.
        res: [usize; 3],
        /// The grid's channels.
        channels: usize,
        /// Values needed.
        expected: usize,
        /// Values present.
        found: usize,
    },
    /// A value or bounding-box coordinate is NaN or infinite.
    #[error("{what} value {index} is {value}: every value must be finite")]
    NonFinite {
        /// Which grid (or its bounding box).
        what: &'static str,
        /// Index into the data (or into the six bbox floats).
        index: usize,
        /// The offending value.
        value: f32,
    },
    /// The `sigma_t` and albedo grids differ in resolution.
    #[error("sigma_t grid is {sigma_t:?} but albedo grid is {albedo:?}: both must have the same resolution")]
    ResolutionMismatch {
        /// Resolution of the `sigma_t` grid.
        sigma_t: [usize; 3],
        /// Resolution of the albedo grid.
        albedo: [usize; 3],
    },
    /// The bounding box is empty along an axis, so no voxel size follows from it.
    #[error(
        "grid bounding box along {axis} is [{min}, {max}]: max must exceed min \
         (or set voxel_size_mm)"
    )]
    BadBbox {
        /// The axis, `x`, `y` or `z`.
        axis: char,
        /// Lower bound.
        min: f32,
        /// Upper bound.
        max: f32,
    },
    /// Extent / res differs between axes, and our voxels are cubic.
    #[error(
        "voxels are not cubic: extent/res is {sizes:?} mm along x, y, z, and axes {a} and {b} \
         differ by more than 1e-4 relative; set voxel_size_mm to override"
    )]
    NonCubic {
        /// Extent / res per axis, mm.
        sizes: [f64; 3],
        /// First axis of a differing pair.
        a: char,
        /// Second axis of a differing pair.
        b: char,
    },
    /// An import option is out of range.
    #[error("import option {0}")]
    Option(String),
    /// The imported volume breaks a voxel rule (e.g. albedo above 1).
    #[error("imported volume is invalid: {0}")]
    Volume(#[from] VolumeError),
}

/// A Mitsuba grid in memory.
#[derive(Clone, Debug, PartialEq)]
pub struct Grid {
    /// Cells along x, y, z.
    pub res: [usize; 3],
    /// Values per cell (1 or 3).
    pub channels: usize,
    /// Bounding-box minimum corner (read as mm on import).
    pub bbox_min: [f32; 3],
    /// Bounding-box maximum corner (read as mm on import).
    pub bbox_max: [f32; 3],
    /// Values indexed `((z * yres + y) * xres + x) * channels + c`.
    pub data: Vec<f32>,
}

impl Grid {
    /// Checks resolution, channels, data length and finiteness (the rules
    /// [`read_grid`] applies); `what` names the grid in errors.
    pub fn check(&self, what: &'static str) -> Result<(), MitsubaError> {
        check_dims(self.res).map_err(MitsubaError::Dims)?;
        if self.channels != 1 && self.channels != 3 {
            return Err(MitsubaError::Channels(self.channels as i64));
        }
        let expected = self.res.iter().product::<usize>() * self.channels;
        if self.data.len() != expected {
            return Err(MitsubaError::DataLength {
                res: self.res,
                channels: self.channels,
                expected,
                found: self.data.len(),
            });
        }
        let bbox = self.bbox_min.iter().chain(&self.bbox_max);
        if let Some((index, &value)) = bbox.enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(MitsubaError::NonFinite { what: "bounding box", index, value });
        }
        if let Some((index, &value)) = self.data.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(MitsubaError::NonFinite { what, index, value });
        }
        Ok(())
    }

    /// The value at cell `n` (linear index), channel `c` (broadcast if 1 channel).
    fn at(&self, n: usize, c: usize) -> f32 {
        if self.channels == 1 { self.data[n] } else { self.data[n * 3 + c] }
    }
}

fn i32_at(bytes: &[u8], at: usize) -> i32 {
    i32::from_le_bytes([bytes[at], bytes[at + 1], bytes[at + 2], bytes[at + 3]])
}

fn f32_at(bytes: &[u8], at: usize) -> f32 {
    f32::from_le_bytes([bytes[at], bytes[at + 1], bytes[at + 2], bytes[at + 3]])
}

/// Parses a Mitsuba `.vol` grid (version 3, float32), checking every rule
/// before sizing anything from the header.
pub fn read_grid(bytes: &[u8]) -> Result<Grid, MitsubaError> {
    let head = &bytes[..bytes.len().min(3)];
    if !b"VOL".starts_with(head) {
        return Err(MitsubaError::BadMagic(head.to_vec()));
    }
    if bytes.len() < HEADER_BYTES {
        return Err(MitsubaError::Truncated { what: "the header", expected: HEADER_BYTES, found: bytes.len() });
    }
    if bytes[3] != 3 {
        return Err(MitsubaError::Version(bytes[3]));
    }
    let encoding = i32_at(bytes, 4);
    if encoding != 1 {
        return Err(MitsubaError::Encoding(encoding));
    }
    let raw = [i32_at(bytes, 8), i32_at(bytes, 12), i32_at(bytes, 16)];
    if raw.iter().any(|&r| r < 1) {
        return Err(MitsubaError::Resolution(raw.map(i64::from)));
    }
    let res = raw.map(|r| r as usize);
    check_dims(res).map_err(MitsubaError::Dims)?;
    let channels = i32_at(bytes, 20);
    if channels != 1 && channels != 3 {
        return Err(MitsubaError::Channels(channels.into()));
    }
    let channels = channels as usize;
    // check_dims bounds the product by 2^26, so this cannot overflow.
    let count = res[0] * res[1] * res[2] * channels;
    let expected = HEADER_BYTES + count * 4;
    if bytes.len() < expected {
        return Err(MitsubaError::Truncated { what: "the data the header describes", expected, found: bytes.len() });
    }
    if bytes.len() > expected {
        return Err(MitsubaError::TrailingBytes { expected, found: bytes.len() });
    }
    let b: Vec<f32> = (0..6).map(|n| f32_at(bytes, 24 + 4 * n)).collect();
    let data = bytes[HEADER_BYTES..].chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    let g = Grid { res, channels, bbox_min: [b[0], b[1], b[2]], bbox_max: [b[3], b[4], b[5]], data };
    g.check("grid")?;
    Ok(g)
}

/// Writes `g` as a Mitsuba `.vol` grid (version 3, float32). The grid is
/// written as given: pass one that [`Grid::check`] accepts.
pub fn write_grid(g: &Grid) -> Vec<u8> {
    let mut out = Vec::with_capacity(HEADER_BYTES + 4 * g.data.len());
    out.extend_from_slice(b"VOL");
    out.push(3);
    let ints = [1, g.res[0], g.res[1], g.res[2], g.channels];
    for v in ints {
        out.extend_from_slice(&(v as i32).to_le_bytes());
    }
    for v in g.bbox_min.iter().chain(&g.bbox_max).chain(&g.data) {
        out.extend_from_slice(&v.to_le_bytes());
    }
    out
}

/// Import parameters the format does not carry.
#[derive(Clone, Debug, PartialEq)]
pub struct Import {
    /// Henyey-Greenstein asymmetry for every voxel, in (-1, 1).
    pub g: f32,
    /// Factor applied to the `sigma_t` grid's values to give 1/mm (>= 0).
    pub density_scale: f32,
    /// Voxel edge, mm; `None` takes extent / res and requires cubic cells.
    pub voxel_size_mm: Option<f64>,
}

impl Default for Import {
    fn default() -> Self {
        Import { g: 0.0, density_scale: 1.0, voxel_size_mm: None }
    }
}

/// The voxel size of a grid by Mitsuba 3's cell-centred convention, mm:
/// extent / res, refused unless the three axes agree within [`CUBIC_TOLERANCE`].
pub fn cubic_voxel_size(g: &Grid) -> Result<f64, MitsubaError> {
    const AXES: [char; 3] = ['x', 'y', 'z'];
    let mut sizes = [0.0f64; 3];
    for a in 0..3 {
        let (min, max) = (g.bbox_min[a], g.bbox_max[a]);
        if max.partial_cmp(&min) != Some(std::cmp::Ordering::Greater) {
            return Err(MitsubaError::BadBbox { axis: AXES[a], min, max });
        }
        sizes[a] = (f64::from(max) - f64::from(min)) / g.res[a] as f64;
    }
    for (a, b) in [(0, 1), (0, 2), (1, 2)] {
        if (sizes[a] - sizes[b]).abs() > CUBIC_TOLERANCE * sizes[a].max(sizes[b]) {
            return Err(MitsubaError::NonCubic { sizes, a: AXES[a], b: AXES[b] });
        }
    }
    Ok((sizes[0] + sizes[1] + sizes[2]) / 3.0)
}

/// Builds a validated base volume from a `sigma_t` grid and an albedo grid of
/// the same resolution. The voxel size comes from `sigma_t`'s bounding box
/// unless `opts.voxel_size_mm` overrides it.
pub fn import(sigma_t: &Grid, albedo: &Grid, opts: &Import) -> Result<BaseVolume, MitsubaError> {
    sigma_t.check("sigma_t grid")?;
    albedo.check("albedo grid")?;
    if sigma_t.res != albedo.res {
        return Err(MitsubaError::ResolutionMismatch { sigma_t: sigma_t.res, albedo: albedo.res });
    }
    if !opts.g.is_finite() || opts.g.abs() >= 1.0 {
        return Err(MitsubaError::Option(format!("g = {}: |g| must be < 1", opts.g)));
    }
    if !opts.density_scale.is_finite() || opts.density_scale < 0.0 {
        return Err(MitsubaError::Option(format!(
            "density_scale = {}: it must be finite and >= 0",
            opts.density_scale
        )));
    }
    let voxel_size = match opts.voxel_size_mm {
        Some(h) => h,
        None => cubic_voxel_size(sigma_t)?,
    };
    let n = sigma_t.res.iter().product::<usize>();
    let rgb = |g: &Grid, n: usize, s: f32| [g.at(n, 0) * s, g.at(n, 1) * s, g.at(n, 2) * s];
    let v = BaseVolume {
        dims: sigma_t.res,
        voxel_size,
        sigma_t: (0..n).map(|i| rgb(sigma_t, i, opts.density_scale)).collect(),
        albedo: (0..n).map(|i| rgb(albedo, i, 1.0)).collect(),
        g: vec![opts.g; n],
    };
    v.validate()?;
    Ok(v)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(res: [usize; 3], channels: usize) -> Grid {
        let n = res.iter().product::<usize>() * channels;
        Grid {
            res,
            channels,
            bbox_min: [0.0; 3],
            bbox_max: [res[0] as f32 * 0.1, res[1] as f32 * 0.1, res[2] as f32 * 0.1],
            data: (0..n).map(|v| v as f32 * 0.01).collect(),
        }
    }

    #[test]
    fn header_bytes_are_as_documented() {
        let b = write_grid(&grid([2, 3, 4], 3));
        assert_eq!(&b[..4], b"VOL\x03");
        assert_eq!(i32_at(&b, 4), 1);
        assert_eq!([i32_at(&b, 8), i32_at(&b, 12), i32_at(&b, 16), i32_at(&b, 20)], [2, 3, 4, 3]);
        assert_eq!(f32_at(&b, 36), 0.2);
        assert_eq!(b.len(), HEADER_BYTES + 4 * 72);
        assert_eq!(f32_at(&b, HEADER_BYTES + 4 * 5), 5.0 * 0.01);
    }

    #[test]
    fn short_prefixes_of_the_magic_are_truncation_not_bad_magic() {
        assert!(matches!(read_grid(b"VO"), Err(MitsubaError::Truncated { found: 2, .. })));
        assert_eq!(read_grid(b"VX"), Err(MitsubaError::BadMagic(b"VX".to_vec())));
        assert!(matches!(read_grid(b""), Err(MitsubaError::Truncated { found: 0, .. })));
    }

    #[test]
    fn cubic_size_is_extent_over_res_and_bbox_must_be_nonempty() {
        let g = grid([4, 8, 2], 1);
        assert!((cubic_voxel_size(&g).unwrap() - 0.1).abs() < 1e-7);
        let mut g2 = g.clone();
        g2.bbox_max[1] = 0.0;
        assert!(matches!(cubic_voxel_size(&g2), Err(MitsubaError::BadBbox { axis: 'y', .. })));
    }
}
