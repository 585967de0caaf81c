//! The compressed-material asset: kind `CMAT`, version [`VERSION`], in the
//! [`crate::asset`] container (versioned, BLAKE3-checksummed, atomic writes).
//!
//! The JSON header is [`Header`]: dimensions, options, the source material's
//! content id, the four arrays' formats and shapes, and the [`Report`]
//! measured when compressing. The payload is, in this order, for each array
//! of `shell_maps`, `shell_weights`, `shell_sh`, `core`: its packed texels
//! (exactly the bytes uploaded, layout in [`super::quant`]) then its f32
//! `(scale, offset)` pairs; then `f_back` as f32 `[texel][c]`. All
//! little-endian. Reading checks the shapes against the dimensions, every
//! length against the payload before allocating, and every parameter and
//! reconstructed value for finiteness; a bad file is an error, never a panic.

use super::quant::{Packed, Shape};
use super::{Channels, CompressError, Compressed, Format, Projection, Report, shapes};
use crate::asset::{self, AssetError};
use crate::hemisphere::Hemisphere;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Container kind of a compressed-material file.
pub const KIND: &[u8; 4] = b"CMAT";
/// Layout version this build reads and writes.
pub const VERSION: u32 = 1;

/// Largest direction grid side a file may declare.
pub const MAX_GRID: usize = 64;
/// Largest texel count per side a file may declare.
pub const MAX_TEXELS: usize = 4096;

/// One packed array in the header.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ArrayHeader {
    /// Upload name.
    pub name: String,
    /// Lane format.
    pub format: Format,
    /// Shape.
    pub shape: Shape,
}

/// The JSON header of a compressed-material file.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Header {
    /// Texels along x and y.
    pub texels: [usize; 2],
    /// View grid side.
    pub view_n: usize,
    /// Light grid side.
    pub light_n: usize,
    /// Tile size, mm.
    pub tile_mm: [f64; 2],
    /// Content id of the source material file, if known.
    pub source_id: Option<String>,
    /// Colour handling of the local shell.
    pub channels: Channels,
    /// View block side.
    pub view_block: usize,
    /// Local-shell terms.
    pub k: usize,
    /// SH bands.
    pub bands: usize,
    /// SH projection.
    pub projection: Projection,
    /// `shell_maps`, `shell_weights`, `shell_sh`, `core`, in that order.
    pub arrays: Vec<ArrayHeader>,
    /// Sizes and errors measured when compressing.
    pub report: Report,
}

/// Names of the arrays, in payload order.
pub const ARRAYS: [&str; 4] = ["shell_maps", "shell_weights", "shell_sh", "core"];

impl Compressed {
    fn packed(&self) -> [&Packed; 4] {
        [&self.maps, &self.weights, &self.sh, &self.core]
    }

    /// Encodes the asset.
    pub fn encode(&self) -> Vec<u8> {
        let header = Header {
            texels: self.texels,
            view_n: self.view_n,
            light_n: self.light_n,
            tile_mm: self.tile_mm,
            source_id: self.source_id.clone(),
            channels: self.channels,
            view_block: self.view_block,
            k: self.k,
            bands: self.bands,
            projection: self.projection,
            arrays: ARRAYS
                .iter()
                .zip(self.packed())
                .map(|(n, p)| ArrayHeader { name: n.to_string(), format: p.format, shape: p.shape })
                .collect(),
            report: self.report.clone(),
        };
        let mut payload = Vec::new();
        for p in self.packed() {
            payload.extend_from_slice(&p.texels);
            payload.extend_from_slice(&p.param_bytes());
        }
        asset::put_f32s(&mut payload, self.f_back.iter().copied());
        asset::encode(KIND, VERSION, &header, &payload)
    }

    /// Decodes and checks an asset; returns it with its content id.
    pub fn decode(bytes: &[u8]) -> Result<(Compressed, String), CompressError> {
        let d = asset::decode::<Header>(bytes, KIND, VERSION)?;
        let h = d.header;
        let bad = |m: String| CompressError::Asset(AssetError::Header(m));
        if h.texels.iter().any(|&t| t == 0 || t > MAX_TEXELS) {
            return Err(bad(format!("texels {:?} must be 1 to {MAX_TEXELS}", h.texels)));
        }
        for (what, n) in [("view_n", h.view_n), ("light_n", h.light_n)] {
            if n == 0 || n > MAX_GRID {
                return Err(bad(format!("{what} {n} must be 1 to {MAX_GRID}")));
            }
        }
        if !(h.tile_mm.iter().all(|x| x.is_finite() && *x > 0.0)) {
            return Err(bad(format!("tile_mm {:?} must be finite and positive", h.tile_mm)));
        }
        if h.view_block == 0 || h.k == 0 || h.bands == 0 || h.bands > crate::sh::MAX_BANDS {
            return Err(bad(format!(
                "view_block {}, k {} and bands {} must be positive (bands at most {})",
                h.view_block,
                h.k,
                h.bands,
                crate::sh::MAX_BANDS
            )));
        }
        let nt = h.texels[0] * h.texels[1];
        let groups = super::local::view_groups(h.view_n, h.view_block).1;
        let biggest = groups.iter().map(Vec::len).max().unwrap_or(1);
        let rank = super::local::rank_bound(h.channels, biggest, h.light_n * h.light_n, nt);
        if h.k > rank {
            return Err(bad(format!("k {} exceeds the rank {rank} of the factored matrices", h.k)));
        }
        let groups = groups.len();
        let expect = shapes(h.texels, h.view_n, h.light_n, groups, h.k, h.channels, h.bands);
        if h.arrays.len() != 4 {
            return Err(bad(format!("{} arrays; a compressed material has 4", h.arrays.len())));
        }
        for ((a, name), shape) in h.arrays.iter().zip(ARRAYS).zip(&expect) {
            if a.name != name || a.shape != *shape {
                return Err(bad(format!(
                    "array {:?} with shape {:?}; expected {name:?} with {shape:?}",
                    a.name, a.shape
                )));
            }
        }
        // Every length, checked against the payload before anything is
        // allocated.
        let limit = d.payload.len();
        let mut need = 0usize;
        for a in &h.arrays {
            let lanes = a.shape.checked_lanes(limit).ok_or_else(|| bad(format!("{} is too large", a.name)))?;
            need = need.saturating_add(lanes.saturating_mul(a.format.bytes()));
            need = need.saturating_add(a.shape.maps().saturating_mul(8));
        }
        need = need.saturating_add(nt * 12);
        if need != d.payload.len() {
            return Err(CompressError::Asset(AssetError::Payload(format!(
                "{} payload bytes; the header describes {need}",
                d.payload.len()
            ))));
        }
        let mut at = 0usize;
        let payload = &d.payload[..];
        let mut take = |n: usize| split(payload, &mut at, n);
        let floats = |b: &[u8]| -> Vec<f32> {
            b.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
        };
        let mut packed = Vec::with_capacity(4);
        for a in &h.arrays {
            let texels = take(a.shape.lanes() * a.format.bytes()).to_vec();
            let params = floats(take(a.shape.maps() * 8));
            let p = Packed::from_texels(a.format, a.shape, texels, &params)
                .map_err(|e| CompressError::Asset(AssetError::Payload(format!("{}: {e}", a.name))))?;
            packed.push(p);
        }
        let f_back = floats(take(nt * 12));
        if f_back.iter().any(|x| !x.is_finite()) {
            return Err(CompressError::Asset(AssetError::Payload("f_back: a value is not finite".into())));
        }
        let mut it = packed.into_iter();
        let mut next = || it.next().ok_or_else(|| bad("missing array".into()));
        let c = Compressed {
            texels: h.texels,
            view_n: h.view_n,
            light_n: h.light_n,
            tile_mm: h.tile_mm,
            source_id: h.source_id,
            channels: h.channels,
            view_block: h.view_block,
            k: h.k,
            bands: h.bands,
            projection: h.projection,
            maps: next()?,
            weights: next()?,
            sh: next()?,
            core: next()?,
            f_back,
            report: h.report,
            views: Hemisphere::new(1),
            lights: Hemisphere::new(1),
            group_of: Vec::new(),
        };
        Ok((c.assemble(), d.id))
    }

    /// Writes the asset atomically; returns its content id.
    pub fn save(&self, path: &Path) -> Result<String, CompressError> {
        let bytes = self.encode();
        asset::write_atomic(path, &bytes).map_err(AssetError::from)?;
        Ok(asset::content_id(&bytes))
    }

    /// Reads an asset.
    pub fn load(path: &Path) -> Result<(Compressed, String), CompressError> {
        let bytes = std::fs::read(path).map_err(AssetError::from)?;
        Compressed::decode(&bytes)
    }
}

/// The `n` bytes of `p` at `*at`, advancing `*at` (lengths checked before).
fn split<'a>(p: &'a [u8], at: &mut usize, n: usize) -> &'a [u8] {
    let s = &p[*at..*at + n];
    *at += n;
    s
}
