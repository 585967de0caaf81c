//! The container every asset file uses (base volumes, materials, and later
//! objects): versioned, little-endian, checksummed, written atomically.
//!
//! Layout (all integers little-endian):
//!
//! | bytes | field |
//! |---|---|
//! | 4 | magic `SRTF` |
//! | 4 | kind, ASCII (`VOL `, `MAT `) |
//! | 4 | u32 version of that kind's layout |
//! | 4 | u32 header length `H` |
//! | H | header: UTF-8 JSON (dimensions, settings, provenance) |
//! | 8 | u64 payload length `P` |
//! | P | payload: the kind's arrays, f32 little-endian unless its docs say otherwise |
//! | 32 | BLAKE3 of every byte before it |
//!
//! The BLAKE3 trailer is both the file's checksum and the asset's identity:
//! the same content gives the same id, which the service uses to address and
//! deduplicate assets.

use serde::Serialize;
use serde::de::DeserializeOwned;
use std::io::Write;
use std::path::Path;

/// The four magic bytes at the start of every asset file.
pub const MAGIC: &[u8; 4] = b"SRTF";
/// Largest header accepted when reading (a header is small JSON).
pub const MAX_HEADER: usize = 16 << 20;

/// Errors reading an asset container.
#[derive(Debug, thiserror::Error)]
pub enum AssetError {
    /// The file is shorter than its header or lengths say.
    #[error("file is truncated: {0}")]
    Truncated(String),
    /// The magic bytes or kind are not what was expected.
    #[error("not a srtf {expected} file (found magic {found:?})")]
    WrongKind {
        /// The kind expected.
        expected: String,
        /// The first eight bytes found.
        found: String,
    },
    /// The layout version is not one this build reads.
    #[error("{kind} file version {found} is not supported (this build reads version {supported})")]
    Version {
        /// The kind.
        kind: String,
        /// The version in the file.
        found: u32,
        /// The version this build reads.
        supported: u32,
    },
    /// The BLAKE3 checksum does not match the content.
    #[error("checksum mismatch: the file is corrupt")]
    Checksum,
    /// The JSON header does not parse.
    #[error("header is not valid: {0}")]
    Header(String),
    /// The payload does not match what the header describes.
    #[error("payload is not valid: {0}")]
    Payload(String),
    /// Reading or writing the file failed.
    #[error("i/o error: {0}")]
    Io(#[from] std::io::Error),
}

/// A decoded container.
#[derive(Debug)]
pub struct Decoded<H> {
    /// The parsed JSON header.
    pub header: H,
    /// The raw payload bytes.
    pub payload: Vec<u8>,
    /// The asset's content id (hex BLAKE3 trailer).
    pub id: String,
}

/// Encodes a container of `kind` (4 ASCII bytes) and `version`.
pub fn encode(kind: &[u8; 4], version: u32, header: &impl Serialize, payload: &[u8]) -> Vec<u8> {
    let header = serde_json::to_vec(header).expect("asset headers are plain data and always serialise");
    let mut out = Vec::with_capacity(24 + header.len() + payload.len() + 32);
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(kind);
    out.extend_from_slice(&version.to_le_bytes());
    out.extend_from_slice(&(header.len() as u32).to_le_bytes());
    out.extend_from_slice(&header);
    out.extend_from_slice(&(payload.len() as u64).to_le_bytes());
    out.extend_from_slice(payload);
    let hash = blake3::hash(&out);
    out.extend_from_slice(hash.as_bytes());
    out
}

/// Decodes and verifies a container of `kind` and `version`.
pub fn decode<H: DeserializeOwned>(bytes: &[u8], kind: &[u8; 4], version: u32) -> Result<Decoded<H>, AssetError> {
    let kind_name = String::from_utf8_lossy(kind).trim().to_string();
    if bytes.len() < 16 {
        return Err(AssetError::Truncated(format!("{} bytes, shorter than the 16-byte preamble", bytes.len())));
    }
    if &bytes[0..4] != MAGIC || &bytes[4..8] != kind {
        return Err(AssetError::WrongKind {
            expected: kind_name,
            found: String::from_utf8_lossy(&bytes[0..8]).to_string(),
        });
    }
    let found = u32::from_le_bytes(bytes[8..12].try_into().unwrap());
    if found != version {
        return Err(AssetError::Version { kind: kind_name, found, supported: version });
    }
    let hlen = u32::from_le_bytes(bytes[12..16].try_into().unwrap()) as usize;
    if hlen > MAX_HEADER {
        return Err(AssetError::Header(format!("header length {hlen} is over the limit of {MAX_HEADER} bytes")));
    }
    let need = 16 + hlen + 8;
    if bytes.len() < need {
        return Err(AssetError::Truncated(format!("{} bytes, but the header says at least {need}", bytes.len())));
    }
    let plen = u64::from_le_bytes(bytes[16 + hlen..need].try_into().unwrap());
    let total = (need as u64).checked_add(plen).and_then(|t| t.checked_add(32));
    match total {
        Some(t) if t == bytes.len() as u64 => {}
        Some(t) if t > bytes.len() as u64 => {
            return Err(AssetError::Truncated(format!("{} bytes, but the header says {t}", bytes.len())));
        }
        _ => {
            return Err(AssetError::Payload(format!(
                "payload length {plen} does not match the file size {}",
                bytes.len()
            )));
        }
    }
    let body = &bytes[..bytes.len() - 32];
    let hash = blake3::hash(body);
    if hash.as_bytes() != &bytes[bytes.len() - 32..] {
        return Err(AssetError::Checksum);
    }
    let header = serde_json::from_slice(&bytes[16..16 + hlen]).map_err(|e| AssetError::Header(e.to_string()))?;
    Ok(Decoded { header, payload: bytes[need..bytes.len() - 32].to_vec(), id: hash.to_hex().to_string() })
}

/// The content id of an encoded container: the hex of its BLAKE3 trailer.
pub fn content_id(bytes: &[u8]) -> String {
    blake3::hash(&bytes[..bytes.len().saturating_sub(32)]).to_hex().to_string()
}

/// Writes `bytes` to `path` atomically: a temporary file in the same
/// directory, flushed to disk, then renamed over the target. A crash leaves
/// either the old file or the new one, never a torn one.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let dir = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p,
        _ => Path::new("."),
    };
    std::fs::create_dir_all(dir)?;
    let mut tmp = tempfile::NamedTempFile::new_in(dir)?;
    tmp.write_all(bytes)?;
    tmp.as_file().sync_all()?;
    tmp.persist(path).map_err(|e| e.error)?;
    Ok(())
}

/// Appends `values` to `out` as little-endian f32.
pub fn put_f32s(out: &mut Vec<u8>, values: impl IntoIterator<Item = f32>) {
    for v in values {
        out.extend_from_slice(&v.to_le_bytes());
    }
}

/// Appends little-endian `u32` values.
pub fn put_u32s(out: &mut Vec<u8>, values: impl IntoIterator<Item = u32>) {
    for v in values {
        out.extend_from_slice(&v.to_le_bytes());
    }
}

/// A cursor over a payload of little-endian values.
pub struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    /// A reader at the start of `bytes`.
    pub fn new(bytes: &'a [u8]) -> Reader<'a> {
        Reader { bytes, at: 0 }
    }

    /// Reads `n` little-endian f32 values, or fails if fewer remain.
    pub fn f32s(&mut self, n: usize, what: &str) -> Result<Vec<f32>, AssetError> {
        let len = n.checked_mul(4).ok_or_else(|| AssetError::Payload(format!("{what}: size overflows")))?;
        if self.bytes.len() - self.at < len {
            return Err(AssetError::Payload(format!(
                "{what}: needs {len} bytes, {} remain",
                self.bytes.len() - self.at
            )));
        }
        let out = self.bytes[self.at..self.at + len]
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect();
        self.at += len;
        Ok(out)
    }

    /// Reads `n` little-endian `u32` values.
    pub fn u32s(&mut self, n: usize, what: &str) -> Result<Vec<u32>, AssetError> {
        Ok(self.f32s(n, what)?.into_iter().map(f32::to_bits).collect())
    }

    /// Fails unless every byte has been read.
    pub fn finish(&self) -> Result<(), AssetError> {
        if self.at != self.bytes.len() {
            return Err(AssetError::Payload(format!("{} trailing bytes", self.bytes.len() - self.at)));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_every_corruption_is_caught() {
        let mut payload = Vec::new();
        put_f32s(&mut payload, [1.0, -2.5, 3.25]);
        let bytes = encode(b"TEST", 3, &serde_json::json!({"n": 3}), &payload);
        let d: Decoded<serde_json::Value> = decode(&bytes, b"TEST", 3).unwrap();
        assert_eq!(d.header["n"], 3);
        assert_eq!(Reader::new(&d.payload).f32s(3, "x").unwrap(), vec![1.0, -2.5, 3.25]);
        assert_eq!(d.id, content_id(&bytes));
        assert!(matches!(decode::<serde_json::Value>(&bytes, b"XXXX", 3), Err(AssetError::WrongKind { .. })));
        assert!(matches!(decode::<serde_json::Value>(&bytes, b"TEST", 4), Err(AssetError::Version { found: 3, .. })));
        for cut in [0, 10, 20, bytes.len() - 1] {
            assert!(
                matches!(decode::<serde_json::Value>(&bytes[..cut], b"TEST", 3), Err(AssetError::Truncated(_))),
                "cut {cut}"
            );
        }
        let mut flipped = bytes.clone();
        flipped[bytes.len() - 40] ^= 1;
        assert!(matches!(decode::<serde_json::Value>(&flipped, b"TEST", 3), Err(AssetError::Checksum)));
        let mut r = Reader::new(&d.payload);
        assert!(r.f32s(4, "x").is_err());
    }

    #[test]
    fn atomic_write_replaces_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.bin");
        write_atomic(&p, b"one").unwrap();
        write_atomic(&p, b"two").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"two");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }
}
