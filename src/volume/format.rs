//! The srtf base-volume file (`.vol` asset, kind `VOL `, version 1): a
//! [`BaseVolume`] in the shared checksummed container of [`crate::asset`].
//!
//! # Specification
//!
//! The file is an asset container (see [`crate::asset`] for the container's
//! own layout) with kind `b"VOL "` (bytes `56 4F 4C 20`) and version `1`.
//! All integers and floats are little-endian.
//!
//! | bytes | field |
//! |---|---|
//! | 4 | magic `SRTF` |
//! | 4 | kind `VOL ` |
//! | 4 | u32 version, `1` |
//! | 4 | u32 header length `H` |
//! | H | header: UTF-8 JSON object (below) |
//! | 8 | u64 payload length `P = 28 * nx * ny * nz` |
//! | P | payload (below) |
//! | 32 | BLAKE3 of every byte before it: the checksum; its lowercase hex is the content id |
//!
//! Header (a JSON object; no other keys are allowed):
//!
//! | key | type | meaning |
//! |---|---|---|
//! | `dims` | `[nx, ny, nz]`, integers | voxels along x, y, z; each in 1..=1024, product at most 2^26 |
//! | `voxel_size_mm` | number | edge of a cubic voxel, mm, in [1e-4, 1e3] |
//! | `provenance` | string, optional | free text saying where the volume came from, e.g. the preset spec as JSON |
//!
//! Payload, with `n = nx * ny * nz` and voxels in the order of
//! [`BaseVolume::index`], `(k * ny + j) * nx + i` (x fastest, then y, then z;
//! `k = 0` is the bottom layer):
//!
//! | bytes | field |
//! |---|---|
//! | 12 n | `sigma_t`, f32 R, G, B per voxel, 1/mm |
//! | 12 n | albedo, f32 R, G, B per voxel, in [0, 1] |
//! | 4 n | Henyey-Greenstein `g`, f32 per voxel, in (-1, 1) |
//!
//! A reader checks, in this order: the container (magic, kind, version,
//! lengths, checksum), the header's dimensions (before anything is sized from
//! them), that the payload is exactly `28 n` bytes, and finally every voxel
//! value with [`BaseVolume::validate`]. Empty voxels (`sigma_t = 0`) are
//! stored like any other.

use super::{BaseVolume, VolumeError, check_dims};
use crate::asset::{self, AssetError, Reader};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The container kind of a base-volume file.
pub const KIND: &[u8; 4] = b"VOL ";
/// The layout version this build writes and reads.
pub const VERSION: u32 = 1;
/// Payload bytes per voxel: 3 + 3 + 1 f32.
pub const BYTES_PER_VOXEL: usize = 7 * 4;

/// Errors reading or writing a base-volume file.
#[derive(Debug, thiserror::Error)]
pub enum VolumeFileError {
    /// The container is malformed: truncated, wrong kind or version, corrupt.
    #[error("base-volume file: {0}")]
    Asset(#[from] AssetError),
    /// The header's dimensions or voxel size, or a voxel value, break a rule.
    #[error("base-volume file holds an invalid volume: {0}")]
    Volume(#[from] VolumeError),
    /// The payload's size does not match the header's dimensions.
    #[error(
        "base-volume payload has {found} bytes, but dims {dims:?} need {expected} \
         (28 bytes per voxel)"
    )]
    PayloadSize {
        /// The header's dimensions.
        dims: [usize; 3],
        /// Payload bytes the dimensions need.
        expected: usize,
        /// Payload bytes found.
        found: usize,
    },
    /// Reading or writing the file failed.
    #[error("base-volume file {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying error.
        source: std::io::Error,
    },
}

/// The JSON header of a base-volume file (see the module docs).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Header {
    /// Voxels along x, y, z.
    pub dims: [usize; 3],
    /// Edge of a cubic voxel, mm.
    pub voxel_size_mm: f64,
    /// Where the volume came from (free text, e.g. a preset spec as JSON).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub provenance: Option<String>,
}

/// A decoded base-volume file.
#[derive(Clone, Debug, PartialEq)]
pub struct VolumeFile {
    /// The volume, validated.
    pub volume: BaseVolume,
    /// The header's provenance, if any.
    pub provenance: Option<String>,
    /// The content id (hex BLAKE3 of the file).
    pub id: String,
}

/// Encodes `v` as a base-volume file. The volume is written as given; use
/// [`save`], or call [`BaseVolume::validate`] first, to refuse invalid volumes.
pub fn encode(v: &BaseVolume, provenance: Option<&str>) -> Vec<u8> {
    let header = Header { dims: v.dims, voxel_size_mm: v.voxel_size, provenance: provenance.map(str::to_string) };
    let n = v.sigma_t.len() * 3 + v.albedo.len() * 3 + v.g.len();
    let mut payload = Vec::with_capacity(n * 4);
    asset::put_f32s(&mut payload, v.sigma_t.iter().flatten().copied());
    asset::put_f32s(&mut payload, v.albedo.iter().flatten().copied());
    asset::put_f32s(&mut payload, v.g.iter().copied());
    asset::encode(KIND, VERSION, &header, &payload)
}

/// Decodes and validates a base-volume file, with its provenance and id.
pub fn decode_file(bytes: &[u8]) -> Result<VolumeFile, VolumeFileError> {
    let d: asset::Decoded<Header> = asset::decode(bytes, KIND, VERSION)?;
    let dims = d.header.dims;
    // Before anything is sized from the header.
    check_dims(dims)?;
    let n = dims[0] * dims[1] * dims[2];
    let expected = n * BYTES_PER_VOXEL;
    if d.payload.len() != expected {
        return Err(VolumeFileError::PayloadSize { dims, expected, found: d.payload.len() });
    }
    let mut r = Reader::new(&d.payload);
    let rgb = |flat: Vec<f32>| -> Vec<[f32; 3]> { flat.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect() };
    let sigma_t = rgb(r.f32s(3 * n, "sigma_t")?);
    let albedo = rgb(r.f32s(3 * n, "albedo")?);
    let g = r.f32s(n, "g")?;
    r.finish()?;
    let volume = BaseVolume { dims, voxel_size: d.header.voxel_size_mm, sigma_t, albedo, g };
    volume.validate()?;
    Ok(VolumeFile { volume, provenance: d.header.provenance, id: d.id })
}

/// Decodes and validates a base-volume file; returns the volume and its
/// content id.
pub fn decode(bytes: &[u8]) -> Result<(BaseVolume, String), VolumeFileError> {
    let f = decode_file(bytes)?;
    Ok((f.volume, f.id))
}

/// Validates `v` and writes it to `path` atomically; returns the content id.
pub fn save(v: &BaseVolume, provenance: Option<&str>, path: &Path) -> Result<String, VolumeFileError> {
    v.validate()?;
    let bytes = encode(v, provenance);
    asset::write_atomic(path, &bytes).map_err(|source| VolumeFileError::Io { path: path.to_path_buf(), source })?;
    Ok(asset::content_id(&bytes))
}

/// Reads, decodes and validates the base-volume file at `path`; returns the
/// volume and its content id.
pub fn load(path: &Path) -> Result<(BaseVolume, String), VolumeFileError> {
    let bytes = std::fs::read(path).map_err(|source| VolumeFileError::Io { path: path.to_path_buf(), source })?;
    decode(&bytes)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::volume::Voxel;

    fn vol() -> BaseVolume {
        let mut v = BaseVolume::filled([3, 2, 2], 0.05, Voxel { sigma_t: [1.0, 2.0, 3.0], albedo: [0.5; 3], g: 0.1 });
        v.set(2, 1, 1, Voxel::EMPTY);
        v.set(1, 0, 1, Voxel { sigma_t: [4.0, 5.0, 6.0], albedo: [0.9, 0.8, 0.7], g: -0.3 });
        v
    }

    #[test]
    fn payload_order_is_sigma_t_albedo_g_x_fastest() {
        let v = vol();
        let bytes = encode(&v, Some("test"));
        let d: asset::Decoded<Header> = asset::decode(&bytes, KIND, VERSION).unwrap();
        assert_eq!(d.header, Header { dims: [3, 2, 2], voxel_size_mm: 0.05, provenance: Some("test".into()) });
        assert_eq!(d.payload.len(), 12 * BYTES_PER_VOXEL);
        let f: Vec<f32> = d.payload.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect();
        let idx = v.index(1, 0, 1);
        assert_eq!(idx, 7);
        assert_eq!(&f[3 * idx..3 * idx + 3], &[4.0, 5.0, 6.0]);
        assert_eq!(&f[36 + 3 * idx..36 + 3 * idx + 3], &[0.9, 0.8, 0.7]);
        assert_eq!(f[72 + idx], -0.3);
        assert_eq!(f[72 + v.index(2, 1, 1)], 0.0);
    }

    #[test]
    fn decode_file_keeps_provenance_and_id() {
        let bytes = encode(&vol(), None);
        let f = decode_file(&bytes).unwrap();
        assert_eq!(f.volume, vol());
        assert_eq!(f.provenance, None);
        assert_eq!(f.id, asset::content_id(&bytes));
        assert!(!String::from_utf8_lossy(&bytes).contains("provenance"));
    }

    #[test]
    fn save_refuses_an_invalid_volume_and_writes_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bad.vol");
        let mut v = vol();
        v.albedo[0][0] = 2.0;
        assert!(matches!(save(&v, None, &p), Err(VolumeFileError::Volume(_))));
        assert!(!p.exists());
        let e = load(&p).unwrap_err();
        assert!(matches!(e, VolumeFileError::Io { .. }) && e.to_string().contains("bad.vol"), "{e}");
    }
}
