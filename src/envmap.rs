//! HDR environment maps: equirectangular EXR or Radiance `.hdr` in, SH
//! light vectors out (with ringing control and a rotation), for environment
//! lighting.
//!
//! Mapping (that of [`crate::sh::project_equirect`]): world +Y up, row 0 at
//! the top (+Y), `u = 0.5 + atan2(x, -z) / (2 pi)`, `v = acos(y) / pi`; the
//! image centre looks along -Z and `u = 0.75` is +X. Values are radiance
//! (W / (m^2 sr) or any consistent unit), linear. Each pixel is weighted by
//! its solid angle at its centre (PHYSICS.md).
//!
//! Rotation: `yaw_deg` turns the environment about +Y (right-handed, so +90
//! degrees takes what was at +X to -Z), applied to the SH coefficients
//! exactly ([`crate::sh::Rotation`]).

use std::io::Cursor;

use glam::DMat3;
use serde::{Deserialize, Serialize};

use crate::image_io::{BudgetError, DecodeBudget, Image, MAX_SIDE, decoded_bytes};
use crate::sh::{self, Window};

/// Errors reading or projecting an environment map.
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    /// The bytes are not an EXR or Radiance HDR file this reader understands.
    #[error("environment map: {0}")]
    Decode(String),
    /// A side is zero or over the limit.
    #[error("environment map: {width} x {height} pixels; each side must be within 1..={MAX_SIDE}")]
    Size {
        /// Width read.
        width: usize,
        /// Height read.
        height: usize,
    },
    /// A pixel is not a finite, non-negative radiance.
    #[error("environment map: pixel ({x}, {y}) channel {channel} is {value}; radiance must be finite and >= 0")]
    Value {
        /// Column.
        x: usize,
        /// Row (0 at the top).
        y: usize,
        /// Channel (0 red, 1 green, 2 blue).
        channel: usize,
        /// The value.
        value: f32,
    },
    /// A parameter is out of range.
    #[error("environment map: {0}")]
    Parameter(String),
    /// The decode's memory is not available ([`DecodeBudget`]).
    #[error("environment map: {0}")]
    Budget(#[from] BudgetError),
}

/// The file formats accepted.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum EnvFormat {
    /// OpenEXR (the first RGBA layer; missing channels read as 0, alpha ignored).
    Exr,
    /// Radiance RGBE (`.hdr`, `.pic`).
    Hdr,
}

impl EnvFormat {
    /// The format the bytes start like: EXR's magic `76 2f 31 01`, or
    /// Radiance's `#?`.
    pub fn sniff(bytes: &[u8]) -> Option<EnvFormat> {
        if bytes.starts_with(&[0x76, 0x2f, 0x31, 0x01]) {
            Some(EnvFormat::Exr)
        } else if bytes.starts_with(b"#?") {
            Some(EnvFormat::Hdr)
        } else {
            None
        }
    }
}

/// Decodes an equirectangular environment map and checks every pixel.
/// Each side is at most [`MAX_SIDE`] (8192: 67M pixels, 805 MB decoded);
/// the decoded image's memory is held from [`DecodeBudget::global`] while
/// it is decoded, read from the file's header first, so concurrent decodes
/// wait for room (up to [`DecodeBudget::WAIT`]) instead of all running.
pub fn decode(bytes: &[u8], format: Option<EnvFormat>) -> Result<Image, EnvError> {
    let format = format
        .or_else(|| EnvFormat::sniff(bytes))
        .ok_or_else(|| EnvError::Decode("neither an OpenEXR nor a Radiance HDR file (unknown magic bytes)".into()))?;
    let img = match format {
        EnvFormat::Exr => decode_exr(bytes)?,
        EnvFormat::Hdr => decode_hdr(bytes)?,
    };
    if img.width == 0 || img.height == 0 || img.width > MAX_SIDE || img.height > MAX_SIDE {
        return Err(EnvError::Size { width: img.width, height: img.height });
    }
    for (p, px) in img.data.iter().enumerate() {
        for (channel, &value) in px.iter().enumerate() {
            if !value.is_finite() || value < 0.0 {
                return Err(EnvError::Value { x: p % img.width, y: p / img.width, channel, value });
            }
        }
    }
    Ok(img)
}

fn decode_exr(bytes: &[u8]) -> Result<Image, EnvError> {
    use exr::prelude::{ReadChannels, ReadLayers, Vec2, read};
    type Out = std::result::Result<Image, String>;
    let meta = exr::meta::MetaData::read_from_buffered(Cursor::new(bytes), false)
        .map_err(|e| EnvError::Decode(format!("OpenEXR: {e}")))?;
    let (w, h) = meta
        .headers
        .iter()
        .map(|h| (h.layer_size.0, h.layer_size.1))
        .max_by_key(|&(w, h)| w as u64 * h as u64)
        .ok_or_else(|| EnvError::Decode("OpenEXR: no layer".into()))?;
    if w == 0 || h == 0 || w > MAX_SIDE || h > MAX_SIDE {
        return Err(EnvError::Size { width: w, height: h });
    }
    let _permit = DecodeBudget::global().acquire(decoded_bytes(w, h), DecodeBudget::WAIT)?;
    let image = read()
        .no_deep_data()
        .largest_resolution_level()
        .rgba_channels(
            |res: Vec2<usize>, _| -> Out {
                if res.0 == 0 || res.1 == 0 || res.0 > MAX_SIDE || res.1 > MAX_SIDE {
                    return Err(format!("{} x {}", res.0, res.1));
                }
                Ok(Image::filled(res.0, res.1, [0.0; 3]))
            },
            |img: &mut Out, pos: Vec2<usize>, (r, g, b, _a): (f32, f32, f32, f32)| {
                if let Ok(img) = img {
                    let w = img.width;
                    img.data[pos.1 * w + pos.0] = [r, g, b];
                }
            },
        )
        .first_valid_layer()
        .all_attributes()
        .from_buffered(Cursor::new(bytes))
        .map_err(|e| EnvError::Decode(format!("OpenEXR: {e}")))?;
    image
        .layer_data
        .channel_data
        .pixels
        .map_err(|size| EnvError::Decode(format!("OpenEXR: {size} pixels is out of range")))
}

fn decode_hdr(bytes: &[u8]) -> Result<Image, EnvError> {
    use image::ImageDecoder;
    let dec = image::codecs::hdr::HdrDecoder::new(Cursor::new(bytes))
        .map_err(|e| EnvError::Decode(format!("Radiance HDR: {e}")))?;
    let (w, h) = dec.dimensions();
    let (w, h) = (w as usize, h as usize);
    if w == 0 || h == 0 || w > MAX_SIDE || h > MAX_SIDE {
        return Err(EnvError::Size { width: w, height: h });
    }
    if dec.total_bytes() != decoded_bytes(w, h) {
        return Err(EnvError::Decode("Radiance HDR: unexpected pixel layout".into()));
    }
    let _permit = DecodeBudget::global().acquire(decoded_bytes(w, h), DecodeBudget::WAIT)?;
    // Decoded straight into the image's own pixels: one copy of the decode
    // in memory, not three (bytes, floats, pixels).
    let mut data = vec![[0f32; 3]; w * h];
    dec.read_image(bytemuck::cast_slice_mut(&mut data)).map_err(|e| EnvError::Decode(format!("Radiance HDR: {e}")))?;
    Ok(Image { width: w, height: h, data })
}

/// How an environment becomes an SH light vector.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvSettings {
    /// SH bands (4 is the paper's).
    pub bands: usize,
    /// Ringing control.
    pub window: WindowSpec,
    /// Rotation about +Y, degrees.
    pub yaw_deg: f64,
}

/// A ringing window, as the scene document names it.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum WindowSpec {
    /// No window.
    None,
    /// `sinc^4(l / bands)` (the default).
    Sinc4,
    /// `1 / (1 + lambda l^2 (l + 1)^2)`.
    Laplacian {
        /// Strength.
        lambda: f64,
    },
}

impl WindowSpec {
    fn window(self) -> Window {
        match self {
            WindowSpec::None => Window::None,
            WindowSpec::Sinc4 => Window::Sinc4,
            WindowSpec::Laplacian { lambda } => Window::Laplacian { lambda },
        }
    }
}

impl Default for EnvSettings {
    fn default() -> Self {
        EnvSettings { bands: 4, window: WindowSpec::Sinc4, yaw_deg: 0.0 }
    }
}

/// A warm rectangular patch of a synthetic sky, equirectangular angles in
/// radians ([`synthetic_sky`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SkyPatch {
    /// Polar angle of its centre (from +Y).
    pub theta: f64,
    /// Azimuth of its centre (`u = phi / 2 pi`).
    pub phi: f64,
    /// Half its extent in `theta`.
    pub half_theta: f64,
    /// Half its extent in `phi`.
    pub half_phi: f64,
    /// Radiance added inside it: red, 0.8 of it in green, none in blue.
    pub radiance: f64,
}

/// A synthetic equirectangular sky for tests and benchmarks: a blue
/// gradient brighter towards +Y (`0.3 + 0.2 cos theta`, `0.4 + 0.3 cos
/// theta`, `0.6 + 0.5 cos theta`) plus a warm patch, sampled at pixel
/// centres (row 0 at +Y, as [`project`] reads it).
pub fn synthetic_sky(width: usize, height: usize, patch: SkyPatch) -> Image {
    let mut data = Vec::with_capacity(width * height);
    for y in 0..height {
        for x in 0..width {
            let theta = std::f64::consts::PI * (y as f64 + 0.5) / height as f64;
            let phi = 2.0 * std::f64::consts::PI * (x as f64 + 0.5) / width as f64;
            let up = theta.cos();
            let inside = (theta - patch.theta).abs() < patch.half_theta && (phi - patch.phi).abs() < patch.half_phi;
            let p = if inside { patch.radiance } else { 0.0 };
            data.push([(0.3 + 0.2 * up + p) as f32, (0.4 + 0.3 * up + 0.8 * p) as f32, (0.6 + 0.5 * up) as f32]);
        }
    }
    Image { width, height, data }
}

/// An environment as SH coefficients per channel, object (world) frame.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EnvSh {
    /// Bands.
    pub bands: usize,
    /// `coeffs[c][i]`.
    pub coeffs: [Vec<f64>; 3],
    /// The smallest reconstructed radiance over the sphere divided by the
    /// largest, per channel (negative: the window leaves ringing).
    pub min_over_max: [f64; 3],
}

impl EnvSh {
    /// Coefficient `i` of every channel, interleaved `[i][c]` (the layout of
    /// the per-vertex arrays).
    pub fn interleaved(&self) -> Vec<f64> {
        (0..self.bands * self.bands).flat_map(|i| (0..3).map(move |c| self.coeffs[c][i])).collect()
    }
}

/// Projects `map` with `settings`: solid-angle weighted projection, then the
/// window, then the rotation.
pub fn project(map: &Image, settings: &EnvSettings) -> Result<EnvSh, EnvError> {
    if settings.bands == 0 || settings.bands > sh::MAX_BANDS {
        return Err(EnvError::Parameter(format!("bands must be within 1..={}", sh::MAX_BANDS)));
    }
    if !settings.yaw_deg.is_finite() {
        return Err(EnvError::Parameter("yaw_deg must be finite".into()));
    }
    let mut coeffs = sh::project_equirect(settings.bands, map.width, map.height, &map.data)
        .map_err(|e| EnvError::Parameter(e.to_string()))?;
    let rot = sh::Rotation::new(settings.bands, DMat3::from_rotation_y(settings.yaw_deg.to_radians()))
        .map_err(|e| EnvError::Parameter(e.to_string()))?;
    let mut min_over_max = [0.0; 3];
    for c in 0..3 {
        settings.window.window().apply(&mut coeffs[c]).map_err(|e| EnvError::Parameter(e.to_string()))?;
        coeffs[c] = rot.apply(&coeffs[c]).map_err(|e| EnvError::Parameter(e.to_string()))?;
        let e = sh::extrema(&coeffs[c], 64).map_err(|e| EnvError::Parameter(e.to_string()))?;
        min_over_max[c] = if e.max > 0.0 { e.min / e.max } else { 0.0 };
    }
    Ok(EnvSh { bands: settings.bands, coeffs, min_over_max })
}
