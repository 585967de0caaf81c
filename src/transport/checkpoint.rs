//! Checkpoints of finished work units, so that an interrupted precompute
//! resumes where it stopped and units can be computed on other machines.
//!
//! A unit's result is one file `unit-<u>.srtfunit` in a directory named by
//! the precompute's key (the BLAKE3 of the volume's content id and the
//! settings), so a checkpoint is only ever reused by the same computation.
//! Files use the [`crate::asset`] container (kind `UNIT`, version 1): the JSON
//! header is [`UnitHeader`], the payload the unit's arrays as little-endian
//! f32 in the order of the header's `arrays`.

use super::{CoreUnit, LightUnit, Unit};
use crate::asset::{self, AssetError, Reader, put_f32s};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// Container kind of a unit checkpoint.
pub const KIND: &[u8; 4] = b"UNIT";
/// Layout version (2: a light entry holds `f_irra_direct` after `f_irra_se`;
/// version-1 checkpoints are refused and their units recomputed).
pub const VERSION: u32 = 2;

/// The JSON header of a unit checkpoint.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct UnitHeader {
    /// The precompute's key.
    pub key: String,
    /// The unit's index.
    pub unit: usize,
    /// Light sample indices of a light group; empty for the core pass.
    pub lights: Vec<usize>,
    /// Scattering events traced, per light entry (or one for the core).
    pub events: Vec<u64>,
    /// Length of every array in the payload, in order.
    pub arrays: Vec<usize>,
}

/// The file of unit `u` under `dir` for precompute `key`.
pub fn path(dir: &Path, key: &str, u: usize) -> PathBuf {
    dir.join(&key[..32.min(key.len())]).join(format!("unit-{u}.srtfunit"))
}

/// Saves a unit's result atomically.
pub fn save(dir: &Path, key: &str, u: usize, unit: &Unit) -> Result<(), AssetError> {
    let mut payload = Vec::new();
    let mut arrays = Vec::new();
    let mut put = |a: &[f32]| {
        arrays.push(a.len());
        put_f32s(&mut payload, a.iter().copied());
    };
    let (lights, events) = match unit {
        Unit::Lights(ls) => {
            for l in ls {
                put(&l.f_shell);
                put(&l.f_shell_se);
                put(&l.f_irra);
                put(&l.f_irra_se);
                put(&l.f_irra_direct);
            }
            (ls.iter().map(|l| l.light).collect(), ls.iter().map(|l| l.events).collect())
        }
        Unit::Core(c) => {
            put(&c.f_core);
            put(&c.f_core_se);
            put(&c.f_back);
            put(&c.f_back_se);
            (vec![], vec![c.events])
        }
    };
    let header = UnitHeader { key: key.to_string(), unit: u, lights, events, arrays };
    asset::write_atomic(&path(dir, key, u), &asset::encode(KIND, VERSION, &header, &payload))?;
    Ok(())
}

/// What a unit's checkpoint must hold.
#[derive(Clone, Debug)]
pub struct Expect {
    /// The light samples of a light group (empty for the core pass).
    pub lights: Vec<usize>,
    /// Length of `f_shell` (and its error) per light, or of `f_core`.
    pub radiance_len: usize,
    /// Length of `f_irra` (and its error) per light, or of `f_back`.
    pub down_len: usize,
}

/// Loads unit `u`'s result if a valid checkpoint for `key` exists. A missing
/// file gives `Ok(None)`; a corrupt or foreign one, or one whose lights or
/// array lengths are not what `expect` says, an error (the caller then
/// recomputes the unit).
pub fn load(dir: &Path, key: &str, u: usize, expect: &Expect) -> Result<Option<Unit>, AssetError> {
    let p = path(dir, key, u);
    let bytes = match std::fs::read(&p) {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(e.into()),
    };
    let d = asset::decode::<UnitHeader>(&bytes, KIND, VERSION)?;
    let h = d.header;
    if h.key != key || h.unit != u {
        return Err(AssetError::Header(format!("{} belongs to another precompute or unit", p.display())));
    }
    if h.lights != expect.lights {
        return Err(AssetError::Header(format!(
            "{} holds lights {:?}, expected {:?}",
            p.display(),
            h.lights,
            expect.lights
        )));
    }
    let per = if expect.lights.is_empty() { 1 } else { expect.lights.len() };
    let want: Vec<usize> = if expect.lights.is_empty() {
        vec![expect.radiance_len, expect.radiance_len, expect.down_len, expect.down_len]
    } else {
        (0..per)
            .flat_map(|_| [expect.radiance_len, expect.radiance_len, expect.down_len, expect.down_len, expect.down_len])
            .collect()
    };
    if h.arrays != want {
        return Err(AssetError::Header(format!("{}: array lengths {:?}, expected {:?}", p.display(), h.arrays, want)));
    }
    let mut r = Reader::new(&d.payload);
    let mut lens = h.arrays.iter();
    let mut next = |what: &str| -> Result<Vec<f32>, AssetError> {
        let n = *lens.next().ok_or_else(|| AssetError::Header(format!("{what}: array missing")))?;
        r.f32s(n, what)
    };
    let unit = if h.lights.is_empty() {
        Unit::Core(CoreUnit {
            f_core: next("f_core")?,
            f_core_se: next("f_core_se")?,
            f_back: next("f_back")?,
            f_back_se: next("f_back_se")?,
            events: h.events.first().copied().unwrap_or(0),
        })
    } else {
        let mut ls = Vec::with_capacity(h.lights.len());
        for (i, &light) in h.lights.iter().enumerate() {
            ls.push(LightUnit {
                light,
                f_shell: next("f_shell")?,
                f_shell_se: next("f_shell_se")?,
                f_irra: next("f_irra")?,
                f_irra_se: next("f_irra_se")?,
                f_irra_direct: next("f_irra_direct")?,
                events: h.events.get(i).copied().unwrap_or(0),
            });
        }
        Unit::Lights(ls)
    };
    r.finish()?;
    Ok(Some(unit))
}
