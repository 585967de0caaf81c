//! Quantisation and packing for the GPU.
//!
//! Every compressed array is a set of *maps* (a map is one scalar function
//! over a 2D domain: the texels of a tile, or the light samples of the
//! hemisphere grid), grouped in *units* (a view group, or a view) of
//! `scalars` maps each. A map's values are stored as codes of one [`Format`]
//! with a per-map `scale` and `offset`; the value the GPU (and
//! [`Packed::values`]) reconstructs is `offset + scale * decode(code)` in f32,
//! with `decode` the hardware's conversion: `code / 255` (unorm8),
//! `code / 65535` (unorm16), the IEEE half (f16) or the float itself (f32).
//! unorm maps span their own `[min, max]` (`offset = min`, `scale = max -
//! min`); an f16 map whose largest magnitude lies in `[2^-14, 2^14]` is
//! stored as it is (`scale = 1`, `offset = 0`: f16 holds it to 2^-11
//! relative, and below 2^-14 to 2^-25 absolute, no worse than 2^-11 of its
//! largest value), any other is divided by its largest magnitude first
//! (`offset = 0`, `scale = max |x|`) so that no value overflows or is lost
//! to f16's subnormals; f32 maps have `scale = 1`, `offset = 0`. An array
//! whose every map has `scale = 1` and `offset = 0` is *plain*
//! ([`Packed::is_plain`]): the renderer skips its parameters.
//!
//! Packing (one layout for every array, so the renderer has one upload
//! path): an RGBA 2D texture array of `width x height` texels whose layer
//! `unit * L + s / 4`, lane `s % 4`, holds map `s` of `unit` (`L =
//! ceil(scalars / 4)` layers per unit, missing lanes zero). So the byte offset
//! of map `s` of `unit` at domain index `i = y * width + x` is
//! `(((unit * L + s / 4) * width * height + i) * 4 + s % 4) * bytes`, little
//! endian. The per-map `(scale, offset)` pairs are a second upload: f32, map
//! `unit * scalars + s` at floats `2 m` and `2 m + 1`.

use serde::{Deserialize, Serialize};

/// The largest magnitudes of an f16 map stored without normalising (scale
/// 1, offset 0): from f16's smallest normal, 2^-14, to 2^14, a quarter of its
/// largest finite value.
const F16_PLAIN_MIN: f32 = 1.0 / 16384.0;
const F16_PLAIN_MAX: f32 = 16384.0;

/// A GPU element format (per lane of an RGBA texel).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Format {
    /// Normalised 8-bit unsigned integer (`Rgba8Unorm`), 1 byte.
    Unorm8,
    /// Normalised 16-bit unsigned integer (`Rgba16Unorm`; wgpu needs the
    /// `TEXTURE_FORMAT_16BIT_NORM` feature for it), 2 bytes.
    Unorm16,
    /// IEEE half float (`Rgba16Float`), 2 bytes.
    F16,
    /// IEEE single float (`Rgba32Float`), 4 bytes: no quantisation.
    F32,
}

impl Format {
    /// Every format, smallest first (the order [`Quant::Smallest`](super::Quant)
    /// tries them in).
    pub const ALL: [Format; 4] = [Format::Unorm8, Format::Unorm16, Format::F16, Format::F32];

    /// Bytes per lane.
    pub fn bytes(self) -> usize {
        match self {
            Format::Unorm8 => 1,
            Format::Unorm16 | Format::F16 => 2,
            Format::F32 => 4,
        }
    }

    /// The largest code of a unorm format (`None` for floats).
    pub fn unorm_max(self) -> Option<f32> {
        match self {
            Format::Unorm8 => Some(255.0),
            Format::Unorm16 => Some(65535.0),
            _ => None,
        }
    }

    /// The value of `code` (the hardware's conversion, before scale and
    /// offset).
    fn decode(self, code: u32) -> f32 {
        match self {
            Format::Unorm8 => code as f32 / 255.0,
            Format::Unorm16 => code as f32 / 65535.0,
            Format::F16 => half::f16::from_bits(code as u16).to_f32(),
            Format::F32 => f32::from_bits(code),
        }
    }
}

/// The shape of a packed array: `units` of `scalars` maps over a
/// `width x height` domain.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shape {
    /// Units (view groups or views).
    pub units: usize,
    /// Maps per unit.
    pub scalars: usize,
    /// Domain width (texels in x, or light samples along the grid's `a` axis).
    pub width: usize,
    /// Domain height.
    pub height: usize,
}

impl Shape {
    /// Values per map, `width * height`.
    pub fn len(&self) -> usize {
        self.width * self.height
    }

    /// Whether the array holds no values.
    pub fn is_empty(&self) -> bool {
        self.maps() == 0 || self.len() == 0
    }

    /// Maps in all, `units * scalars`.
    pub fn maps(&self) -> usize {
        self.units * self.scalars
    }

    /// RGBA layers per unit, `ceil(scalars / 4)`.
    pub fn layers_per_unit(&self) -> usize {
        self.scalars.div_ceil(4)
    }

    /// RGBA layers in all.
    pub fn layers(&self) -> usize {
        self.units * self.layers_per_unit()
    }

    /// Lane index (in lanes, not bytes) of map `m` at domain index `i`.
    pub fn lane(&self, m: usize, i: usize) -> usize {
        let (unit, s) = (m / self.scalars, m % self.scalars);
        ((unit * self.layers_per_unit() + s / 4) * self.len() + i) * 4 + s % 4
    }

    /// Lanes in the packed texture array (padding included).
    pub fn lanes(&self) -> usize {
        self.layers() * self.len() * 4
    }

    /// The element count, checked against overflow and a limit.
    pub(crate) fn checked_lanes(&self, limit: usize) -> Option<usize> {
        let l = self.scalars.div_ceil(4).checked_mul(self.units)?.checked_mul(self.width)?.checked_mul(self.height)?;
        let l = l.checked_mul(4)?;
        (l <= limit).then_some(l)
    }
}

/// One quantised, packed array.
#[derive(Clone, Debug, PartialEq)]
pub struct Packed {
    /// Its element format.
    pub format: Format,
    /// Its shape.
    pub shape: Shape,
    /// Per-map `scale`, length `shape.maps()`.
    pub scale: Vec<f32>,
    /// Per-map `offset`, length `shape.maps()`.
    pub offset: Vec<f32>,
    /// The reconstructed values, map-major (`values[m * len + i]`), as the
    /// GPU computes them.
    pub values: Vec<f32>,
    /// The packed texture array, ready for upload (see the module docs).
    pub texels: Vec<u8>,
}

impl Packed {
    /// Quantises `logical` (map-major, `shape.maps() * shape.len()` finite
    /// values) to `format`.
    pub fn quantise(format: Format, shape: Shape, logical: &[f32]) -> Packed {
        let len = shape.len();
        debug_assert_eq!(logical.len(), shape.maps() * len);
        let mut scale = vec![1.0f32; shape.maps()];
        let mut offset = vec![0.0f32; shape.maps()];
        let mut codes = vec![0u32; logical.len()];
        for m in 0..shape.maps() {
            let xs = &logical[m * len..(m + 1) * len];
            let cs = &mut codes[m * len..(m + 1) * len];
            match format {
                Format::Unorm8 | Format::Unorm16 => {
                    let max_code = format.unorm_max().unwrap_or(1.0);
                    let lo = xs.iter().copied().fold(f32::INFINITY, f32::min);
                    let hi = xs.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                    let (lo, hi) = if lo.is_finite() { (lo, hi) } else { (0.0, 0.0) };
                    offset[m] = lo;
                    scale[m] = hi - lo;
                    if hi > lo {
                        let inv = max_code as f64 / (hi as f64 - lo as f64);
                        for (c, &x) in cs.iter_mut().zip(xs) {
                            *c = ((x as f64 - lo as f64) * inv).round().clamp(0.0, max_code as f64) as u32;
                        }
                    }
                }
                Format::F16 => {
                    let big = xs.iter().fold(0.0f32, |a, x| a.max(x.abs()));
                    // Within [2^-14, 2^14] the values are stored as they
                    // are (scale 1): f16 holds them to 2^-11 relative, and
                    // below 2^-14 to 2^-25 absolute, no worse than 2^-11 of
                    // `big`; the renderer then skips the parameters.
                    let plain = (F16_PLAIN_MIN..=F16_PLAIN_MAX).contains(&big);
                    scale[m] = if plain || !(big > 0.0 && big.is_finite()) { 1.0 } else { big };
                    for (c, &x) in cs.iter_mut().zip(xs) {
                        *c = half::f16::from_f32(x / scale[m]).to_bits() as u32;
                    }
                }
                Format::F32 => {
                    for (c, &x) in cs.iter_mut().zip(xs) {
                        *c = x.to_bits();
                    }
                }
            }
        }
        Packed::from_codes(format, shape, scale, offset, &codes)
    }

    /// Builds the values and texels from codes (map-major).
    fn from_codes(format: Format, shape: Shape, scale: Vec<f32>, offset: Vec<f32>, codes: &[u32]) -> Packed {
        let len = shape.len();
        let b = format.bytes();
        let mut texels = vec![0u8; shape.lanes() * b];
        let mut values = vec![0.0f32; codes.len()];
        for m in 0..shape.maps() {
            for i in 0..len {
                let code = codes[m * len + i];
                values[m * len + i] = offset[m] + scale[m] * format.decode(code);
                let at = shape.lane(m, i) * b;
                texels[at..at + b].copy_from_slice(&code.to_le_bytes()[..b]);
            }
        }
        Packed { format, shape, scale, offset, values, texels }
    }

    /// Rebuilds an array from its packed texels and `(scale, offset)` pairs
    /// (as read from a file). Refuses non-finite parameters or values.
    pub fn from_texels(format: Format, shape: Shape, texels: Vec<u8>, params: &[f32]) -> Result<Packed, String> {
        let b = format.bytes();
        if texels.len() != shape.lanes() * b || params.len() != 2 * shape.maps() {
            return Err(format!(
                "{} texel bytes and {} parameters for a {shape:?} array of {format:?}",
                texels.len(),
                params.len()
            ));
        }
        if params.iter().any(|p| !p.is_finite()) {
            return Err("a scale or offset is not finite".into());
        }
        let scale: Vec<f32> = params.iter().step_by(2).copied().collect();
        let offset: Vec<f32> = params.iter().skip(1).step_by(2).copied().collect();
        let len = shape.len();
        let mut values = vec![0.0f32; shape.maps() * len];
        for m in 0..shape.maps() {
            for i in 0..len {
                let at = shape.lane(m, i) * b;
                let mut raw = [0u8; 4];
                raw[..b].copy_from_slice(&texels[at..at + b]);
                let v = offset[m] + scale[m] * format.decode(u32::from_le_bytes(raw));
                if !v.is_finite() {
                    return Err(format!("value {i} of map {m} is not finite"));
                }
                values[m * len + i] = v;
            }
        }
        Ok(Packed { format, shape, scale, offset, values, texels })
    }

    /// Whether every value is its decoded code (scale 1 and offset 0 in a
    /// float format), so that a renderer need not read the parameters.
    pub fn is_plain(&self) -> bool {
        self.format.unorm_max().is_none()
            && self.scale.iter().all(|&s| s == 1.0)
            && self.offset.iter().all(|&o| o == 0.0)
    }

    /// The `(scale, offset)` pairs as uploaded: f32, map-major.
    pub fn params(&self) -> Vec<f32> {
        self.scale.iter().zip(&self.offset).flat_map(|(s, o)| [*s, *o]).collect()
    }

    /// The `(scale, offset)` pairs as little-endian bytes.
    pub fn param_bytes(&self) -> Vec<u8> {
        self.params().iter().flat_map(|x| x.to_le_bytes()).collect()
    }

    /// Bytes uploaded for this array: texels plus parameters.
    pub fn bytes(&self) -> usize {
        self.texels.len() + 8 * self.shape.maps()
    }

    /// The reconstructed value of map `m` at domain index `i`.
    #[inline]
    pub fn value(&self, m: usize, i: usize) -> f32 {
        self.values[m * self.shape.len() + i]
    }
}
