//! The material asset: the tabulated shell transport of one base volume.
//!
//! File layout: the [`crate::asset`] container with kind `MAT `, version 2.
//! The JSON header is [`Header`]; the payload is, in this order, each as
//! little-endian f32 with channel fastest, then texel (`ty * TX + tx`), then
//! view, then light:
//!
//! | array | shape | unit |
//! |---|---|---|
//! | `f_shell`, `f_shell_se` | `[light][view][texel][3]` | 1/sr |
//! | `f_core`, `f_core_se` | `[view][texel][3]` | 1 |
//! | `f_irra`, `f_irra_se` | `[light][texel][3]` | 1 |
//! | `f_back`, `f_back_se` | `[texel][3]` | 1 |
//! | `f_irra_direct` | `[light][texel][3]` | 1 |
//!
//! `f_irra_direct` (version 2) is the unscattered part of `f_irra`, which the
//! split-incidence core kernel needs ([`crate::core::slab::CoreKernel`]).
//! Version-1 files (without it) still load, with `f_irra_direct = None`;
//! the classical kernel works on them and the split kernel refuses them.
//!
//! `*_se` is the standard error of the value beside it. Directions are the
//! samples of [`crate::hemisphere::Hemisphere`] with `n = view_n` and
//! `n = light_n`, in the base volume's local frame (z out of the surface).

use super::Settings;
use crate::asset::{self, AssetError, Reader, put_f32s};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Container kind of a material file.
pub const KIND: &[u8; 4] = b"MAT ";
/// Layout version this build reads and writes.
pub const VERSION: u32 = 2;
/// The previous layout, still read: no `f_irra_direct`.
pub const VERSION_1: u32 = 1;

/// The tabulated functions with their standard errors.
#[derive(Clone, Debug, PartialEq)]
pub struct Tables {
    /// The settings that produced them.
    pub settings: Settings,
    /// Tile size in x and y, mm (one base volume).
    pub tile_mm: [f64; 2],
    /// `f_shell[light][view][texel][c]`, 1/sr per unit `E_perp`.
    pub f_shell: Vec<f32>,
    /// Standard error of `f_shell`.
    pub f_shell_se: Vec<f32>,
    /// `f_core[view][texel][c]`, per unit radiance from below.
    pub f_core: Vec<f32>,
    /// Standard error of `f_core`.
    pub f_core_se: Vec<f32>,
    /// `f_irra[light][texel][c]`, per unit `E_perp`.
    pub f_irra: Vec<f32>,
    /// Standard error of `f_irra`.
    pub f_irra_se: Vec<f32>,
    /// `f_back[texel][c]`: fraction of diffuse light from below returned down.
    pub f_back: Vec<f32>,
    /// Standard error of `f_back`.
    pub f_back_se: Vec<f32>,
    /// `f_irra_direct[light][texel][c]`: the unscattered (collimated) part of
    /// `f_irra`, computed deterministically; `None` in a version-1 file.
    pub f_irra_direct: Option<Vec<f32>>,
    /// Scattering events traced in all.
    pub events: u64,
    /// Thickness of the shell, `nz h` in mm (the depth an object's core
    /// starts at); `None` in files written before it was recorded.
    pub shell_depth_mm: Option<f64>,
}

/// The JSON header of a material file.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Header {
    /// The settings of the precompute.
    pub settings: Settings,
    /// Tile size, mm.
    pub tile_mm: [f64; 2],
    /// Content id of the base volume it was computed from, if known.
    pub volume_id: Option<String>,
    /// Scattering events traced.
    pub events: u64,
    /// Thickness of the shell, mm (absent in older files).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shell_depth_mm: Option<f64>,
}

impl Tables {
    /// Texel count.
    pub fn texels(&self) -> usize {
        self.settings.texels[0] * self.settings.texels[1]
    }

    /// The relative RMS standard error of `f_shell` over every tabulated
    /// value, `sqrt(sum se^2 / sum f^2)`: the material's reported noise.
    pub fn f_shell_rel_rms_se(&self) -> f64 {
        let (mut n, mut d) = (0.0f64, 0.0f64);
        for (x, s) in self.f_shell.iter().zip(&self.f_shell_se) {
            n += (*s as f64) * (*s as f64);
            d += (*x as f64) * (*x as f64);
        }
        (n / d.max(1e-300)).sqrt()
    }

    /// Index of `f_shell[l][v][t][c]`.
    #[inline]
    pub fn shell_index(&self, l: usize, v: usize, t: usize, c: usize) -> usize {
        let nv = self.settings.view_n * self.settings.view_n;
        ((l * nv + v) * self.texels() + t) * 3 + c
    }

    /// Expected array lengths: shell, core, irra, back.
    fn lengths(s: &Settings) -> [usize; 4] {
        let nt = s.texels[0] * s.texels[1] * 3;
        let (nv, nl) = (s.view_n * s.view_n, s.light_n * s.light_n);
        [nl * nv * nt, nv * nt, nl * nt, nt]
    }

    /// Encodes the tables as a material file.
    pub fn encode(&self, volume_id: Option<&str>) -> Vec<u8> {
        let header = Header {
            settings: self.settings.clone(),
            tile_mm: self.tile_mm,
            volume_id: volume_id.map(str::to_string),
            events: self.events,
            shell_depth_mm: self.shell_depth_mm,
        };
        let mut payload = Vec::new();
        for a in [
            &self.f_shell,
            &self.f_shell_se,
            &self.f_core,
            &self.f_core_se,
            &self.f_irra,
            &self.f_irra_se,
            &self.f_back,
            &self.f_back_se,
        ] {
            put_f32s(&mut payload, a.iter().copied());
        }
        match &self.f_irra_direct {
            Some(d) => {
                put_f32s(&mut payload, d.iter().copied());
                asset::encode(KIND, VERSION, &header, &payload)
            }
            // Without the unscattered part the file is a version-1 file.
            None => asset::encode(KIND, VERSION_1, &header, &payload),
        }
    }

    /// Decodes a material file, returning the tables, header and content id.
    pub fn decode(bytes: &[u8]) -> Result<(Tables, Header, String), AssetError> {
        let version = bytes.get(8..12).map(|b| u32::from_le_bytes(b.try_into().unwrap()));
        let v1 = version == Some(VERSION_1);
        let d = asset::decode::<Header>(bytes, KIND, if v1 { VERSION_1 } else { VERSION })?;
        let s = &d.header.settings;
        s.validate().map_err(|e| AssetError::Header(e.to_string()))?;
        let [ls, lc, li, lb] = Tables::lengths(s);
        let mut r = Reader::new(&d.payload);
        let mut t = Tables {
            settings: s.clone(),
            tile_mm: d.header.tile_mm,
            f_shell: r.f32s(ls, "f_shell")?,
            f_shell_se: r.f32s(ls, "f_shell_se")?,
            f_core: r.f32s(lc, "f_core")?,
            f_core_se: r.f32s(lc, "f_core_se")?,
            f_irra: vec![],
            f_irra_se: vec![],
            f_back: vec![],
            f_back_se: vec![],
            f_irra_direct: None,
            events: d.header.events,
            shell_depth_mm: d.header.shell_depth_mm,
        };
        t.f_irra = r.f32s(li, "f_irra")?;
        t.f_irra_se = r.f32s(li, "f_irra_se")?;
        t.f_back = r.f32s(lb, "f_back")?;
        t.f_back_se = r.f32s(lb, "f_back_se")?;
        if !v1 {
            t.f_irra_direct = Some(r.f32s(li, "f_irra_direct")?);
        }
        r.finish()?;
        if !(t.tile_mm[0].is_finite() && t.tile_mm[1].is_finite() && t.tile_mm[0] > 0.0 && t.tile_mm[1] > 0.0) {
            return Err(AssetError::Header(format!("tile_mm {:?} must be finite and positive", t.tile_mm)));
        }
        if [&t.f_shell, &t.f_shell_se, &t.f_core, &t.f_core_se, &t.f_irra, &t.f_irra_se, &t.f_back, &t.f_back_se]
            .iter()
            .any(|a| a.iter().any(|x| !x.is_finite()))
            || t.f_irra_direct.as_ref().is_some_and(|a| a.iter().any(|x| !x.is_finite()))
        {
            return Err(AssetError::Payload("a tabulated value is not finite".into()));
        }
        Ok((t, d.header.clone(), d.id))
    }

    /// Writes a material file atomically; returns its content id.
    pub fn save(&self, volume_id: Option<&str>, path: &Path) -> Result<String, AssetError> {
        let bytes = self.encode(volume_id);
        asset::write_atomic(path, &bytes)?;
        Ok(asset::content_id(&bytes))
    }

    /// Reads a material file.
    pub fn load(path: &Path) -> Result<(Tables, Header, String), AssetError> {
        Tables::decode(&std::fs::read(path)?)
    }
}
