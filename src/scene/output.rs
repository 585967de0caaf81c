//! The output images of a scene and their tone map, the same for every
//! renderer (reference and real-time):
//!
//! - EXR: `linear * 2^exposure` as 32-bit floats ([`expose`], [`write_image`]);
//! - PNG: `linear * 2^exposure`, clamped to [0, 1] (NaN to 0), then the sRGB
//!   transfer function (IEC 61966-2-1), rounded to 8 bits: per value
//!   [`crate::image_io::tone_map`], which [`crate::image_io::write_png`] applies.
//!
//! `exposure` is the document's `image.exposure` (EV stops, default 0).

use std::path::Path;

use crate::image_io::{Image, ImageError, write_exr, write_png};

pub use crate::image_io::tone_map;

/// An output file format, from the file name's extension.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OutputFormat {
    /// OpenEXR, linear float RGB times `2^exposure`.
    Exr,
    /// 8-bit sRGB PNG through [`tone_map`].
    Png,
}

impl OutputFormat {
    /// The format of `path`'s extension (`exr` or `png`, any case), or `None`.
    pub fn from_path(path: &Path) -> Option<OutputFormat> {
        match path.extension()?.to_str()?.to_ascii_lowercase().as_str() {
            "exr" => Some(OutputFormat::Exr),
            "png" => Some(OutputFormat::Png),
            _ => None,
        }
    }
}

/// `2^exposure`: the factor every output value is multiplied by.
pub fn exposure_scale(exposure: f32) -> f32 {
    exposure.exp2()
}

/// The image times `2^exposure` (what an EXR output holds; also right for a
/// standard-error image, which scales the same way).
pub fn expose(img: &Image, exposure: f32) -> Image {
    let k = exposure_scale(exposure);
    Image { width: img.width, height: img.height, data: img.data.iter().map(|p| p.map(|v| v * k)).collect() }
}

/// Writes `img` (linear) in `format` with the document's tone map (module docs), atomically.
pub fn write_image(path: &Path, format: OutputFormat, img: &Image, exposure: f32) -> Result<(), ImageError> {
    if !exposure.is_finite() {
        return Err(ImageError::Exposure(exposure));
    }
    match format {
        OutputFormat::Exr if exposure == 0.0 => write_exr(path, img),
        OutputFormat::Exr => write_exr(path, &expose(img, exposure)),
        OutputFormat::Png => write_png(path, img, exposure),
    }
}
