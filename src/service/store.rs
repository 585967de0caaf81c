//! The service's store: content-addressed blobs on disk and metadata in an
//! embedded redb database.
//!
//! # Layout of the data directory
//! - `blobs/<first two hex>/<id>`: the bytes of one asset. `id` is the
//!   asset's content id ([`content_id`]): for the crate's own containers
//!   (volumes, materials, compressed materials, objects) the hex of their
//!   BLAKE3 trailer, i.e. the id [`crate::asset::content_id`] gives and that
//!   an object's header records for its material; for foreign files (mesh
//!   and environment uploads) the BLAKE3 of all the bytes.
//! - `meta.redb`: tables `assets` (id -> [`AssetRecord`] JSON) and `jobs`
//!   (id -> [`super::jobs::JobRecord`] JSON).
//! - `blobs/<first two hex>/<id>.json` and `jobs/<id>.json`: each record
//!   again, as a sidecar file ("Sidecars and rebuild").
//! - `checkpoints/<job id>/`: finished work units of running material jobs.
//!
//! # Durability
//! A blob is written to a temporary file in its final directory, fsynced,
//! renamed over its name, and the directory is fsynced: after a crash the
//! name holds either nothing or the whole blob. Its record is committed to
//! redb (fsync on commit) only after that, so a committed record always
//! names a complete blob; a blob without a record (a crash between the two)
//! is harmless and is adopted when the same bytes arrive again. Every read
//! recomputes the hash and refuses a blob whose bytes do not match its id.
//!
//! # Damage and repair
//! "Already stored" means a blob whose bytes hash to its id, never just one
//! of the right size: [`Store::put`] and [`Store::has`] hash the blob, so
//! a same-size corruption is rewritten when the original bytes arrive again
//! (an upload, or a job that makes them) and a job whose result is damaged
//! runs again. A blob found damaged (by a read, a put or [`Store::scrub`])
//! is remembered in memory with its reason; records carry it as `damaged`,
//! and a repair clears it. The record itself never stores the mark: the
//! blob is the truth, and a scrub at start finds the damage again.
//!
//! # Sidecars and rebuild
//! Every asset and job record is also written, durably and before the
//! database commit, as a small JSON file: an asset's beside its blob, a
//! job's in `jobs/`. A raw upload cannot tell its own name, import options
//! or links, so without them a lost database would lose those. When
//! `meta.redb` cannot be opened (truncated, corrupt), it is moved aside as
//! `meta.redb.damaged-<unix seconds>`, a new one is built from the
//! sidecars, and [`Store::rebuilt`] says why, so the job system can fail
//! the jobs that were unfinished with that reason. A store from a build
//! without sidecars gets them written at open.

use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use redb::{Database, ReadableDatabase, ReadableTable, TableDefinition, TableHandle};
use serde::{Deserialize, Serialize};

/// Asset records by id.
const ASSETS: TableDefinition<&str, &[u8]> = TableDefinition::new("assets");
/// Job records by id.
const JOBS: TableDefinition<&str, &[u8]> = TableDefinition::new("jobs");

/// Errors of the store.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// Reading or writing a file failed.
    #[error("store i/o: {0}")]
    Io(#[from] std::io::Error),
    /// The database failed.
    #[error("store database: {0}")]
    Db(String),
    /// A record does not parse (written by an incompatible build, or corrupt).
    #[error("store record {key}: {message}")]
    Record {
        /// The record's key.
        key: String,
        /// What is wrong.
        message: String,
    },
    /// A blob's bytes do not hash to its id, or the blob of a record is
    /// missing.
    #[error("stored asset {0} is damaged: its bytes do not match its id")]
    Corrupt(String),
    /// No blob or record with this id.
    #[error("no asset {0}")]
    Missing(String),
}

impl From<redb::Error> for StoreError {
    fn from(e: redb::Error) -> Self {
        StoreError::Db(e.to_string())
    }
}

macro_rules! db_err {
    ($($t:ty),*) => {$(impl From<$t> for StoreError {
        fn from(e: $t) -> Self { StoreError::Db(e.to_string()) }
    })*};
}
db_err!(redb::DatabaseError, redb::TransactionError, redb::TableError, redb::StorageError, redb::CommitError);

/// What an asset is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AssetKind {
    /// A base volume in srtf's own format (uploads in other formats are converted).
    Volume,
    /// A mesh file as uploaded (OBJ, PLY, glTF, GLB).
    Mesh,
    /// An environment map as uploaded (EXR, HDR).
    Environment,
    /// A material file (`MAT `): the tabulated shell transport.
    Material,
    /// A compressed material (`CMAT`) for the GPU renderer.
    Compressed,
    /// An object file (`OBJ `): mesh, material id, core radiance and transfer.
    Object,
}

impl AssetKind {
    /// Every kind.
    pub const ALL: [AssetKind; 6] = [
        AssetKind::Volume,
        AssetKind::Mesh,
        AssetKind::Environment,
        AssetKind::Material,
        AssetKind::Compressed,
        AssetKind::Object,
    ];

    /// Whether the bytes are one of the crate's checksummed containers,
    /// whose content id is their BLAKE3 trailer.
    pub fn is_container(self) -> bool {
        !matches!(self, AssetKind::Mesh | AssetKind::Environment)
    }

    /// The lowercase name, as in JSON and URLs.
    pub fn name(self) -> &'static str {
        match self {
            AssetKind::Volume => "volume",
            AssetKind::Mesh => "mesh",
            AssetKind::Environment => "environment",
            AssetKind::Material => "material",
            AssetKind::Compressed => "compressed",
            AssetKind::Object => "object",
        }
    }
}

/// The content id of `bytes` stored as `kind` (see the module docs).
pub fn content_id(kind: AssetKind, bytes: &[u8]) -> String {
    if kind.is_container() && bytes.len() >= 32 {
        crate::asset::content_id(bytes)
    } else {
        blake3::hash(bytes).to_hex().to_string()
    }
}

/// Whether `bytes` match `id` as `kind`: for containers, the trailer must
/// also equal the hash of what precedes it.
fn verify(kind: AssetKind, id: &str, bytes: &[u8]) -> bool {
    if kind.is_container() {
        bytes.len() >= 32 && {
            let h = blake3::hash(&bytes[..bytes.len() - 32]);
            h.as_bytes() == &bytes[bytes.len() - 32..] && h.to_hex().as_str() == id
        }
    } else {
        blake3::hash(bytes).to_hex().as_str() == id
    }
}

/// Whether `s` looks like a content id (64 lowercase hex digits); anything
/// else is never used as a path.
pub fn is_id(s: &str) -> bool {
    s.len() == 64 && s.bytes().all(|b| b.is_ascii_digit() || (b'a'..=b'f').contains(&b))
}

/// The metadata of one stored asset.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct AssetRecord {
    /// Content id (64 hex digits).
    pub id: String,
    /// What it is.
    pub kind: AssetKind,
    /// A human name (the upload's file name, the preset, the job's kind).
    pub name: String,
    /// Size of the blob, bytes.
    pub size: u64,
    /// When it was first stored, RFC 3339 UTC.
    pub created: String,
    /// Kind-specific facts: dimensions, import options and report, the job
    /// that made it, the ids it was made from.
    pub parameters: serde_json::Value,
    /// Why the stored bytes cannot be used (they do not hash to the id, or
    /// the blob is missing), when a read or a scrub found so; absent when
    /// intact. Upload the original bytes again, or re-run the job that made
    /// them, to repair it. Never persisted (module docs).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub damaged: Option<String>,
}

/// What [`Store::scrub`] found.
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct ScrubReport {
    /// Blobs checked.
    pub checked: usize,
    /// Bytes hashed.
    pub bytes: u64,
    /// Ids found damaged.
    pub damaged: Vec<String>,
    /// Whether the scrub went through every record (false: stopped early).
    pub complete: bool,
}

/// The store: a data directory and its database.
pub struct Store {
    dir: PathBuf,
    db: Database,
    /// Damaged assets: id -> reason (module docs).
    damaged: Mutex<BTreeMap<String, String>>,
    /// Why the database was rebuilt from the sidecars at open, if it was.
    rebuilt: Option<String>,
}

/// Opens or creates the database with both tables.
fn open_db(path: &Path) -> Result<Database, StoreError> {
    let db = Database::create(path)?;
    let w = db.begin_write()?;
    {
        w.open_table(ASSETS)?;
        w.open_table(JOBS)?;
    }
    w.commit()?;
    Ok(db)
}

impl Store {
    /// Opens (creating if needed) the store in `dir`; a database that does
    /// not open is rebuilt from the sidecars (module docs).
    pub fn open(dir: &Path) -> Result<Store, StoreError> {
        std::fs::create_dir_all(dir.join("blobs"))?;
        std::fs::create_dir_all(dir.join("jobs"))?;
        let path = dir.join("meta.redb");
        let (db, rebuilt) = match open_db(&path) {
            Ok(db) => (db, None),
            Err(e) => {
                let aside = dir.join(format!("meta.redb.damaged-{}", unix_now() as u64));
                tracing::error!(error = %e, aside = %aside.display(), "the metadata database does not open: rebuilding it from the sidecar records");
                std::fs::rename(&path, &aside)?;
                (
                    open_db(&path)?,
                    Some(format!("the metadata database did not open ({e}) and was rebuilt from the sidecar records")),
                )
            }
        };
        let store = Store { dir: dir.to_path_buf(), db, damaged: Mutex::new(BTreeMap::new()), rebuilt };
        if store.rebuilt.is_some() {
            store.load_sidecars()?;
        } else {
            store.write_missing_sidecars()?;
        }
        Ok(store)
    }

    /// Why the database was rebuilt from the sidecars when it was opened
    /// (none: it opened).
    pub fn rebuilt(&self) -> Option<&str> {
        self.rebuilt.as_deref()
    }

    fn asset_sidecar(&self, id: &str) -> PathBuf {
        self.dir.join("blobs").join(&id[..2]).join(format!("{id}.json"))
    }

    fn job_sidecar(&self, id: &str) -> PathBuf {
        self.dir.join("jobs").join(format!("{id}.json"))
    }

    /// Fills an empty database from the sidecar files; unreadable ones are
    /// skipped with a warning.
    fn load_sidecars(&self) -> Result<(), StoreError> {
        let mut files: Vec<(TableDefinition<&str, &[u8]>, PathBuf)> = Vec::new();
        for sub in std::fs::read_dir(self.dir.join("blobs"))? {
            let sub = sub?.path();
            if sub.is_dir() {
                for f in std::fs::read_dir(&sub)? {
                    files.push((ASSETS, f?.path()));
                }
            }
        }
        for f in std::fs::read_dir(self.dir.join("jobs"))? {
            files.push((JOBS, f?.path()));
        }
        let (mut assets, mut jobs) = (0usize, 0usize);
        let w = self.db.begin_write()?;
        {
            for (table, f) in files {
                let Some(id) = f.file_name().and_then(|n| n.to_str()).and_then(|n| n.strip_suffix(".json")) else {
                    continue;
                };
                if !is_id(id) {
                    continue;
                }
                let bytes = match std::fs::read(&f) {
                    Ok(b) if serde_json::from_slice::<serde_json::Value>(&b).is_ok() => b,
                    _ => {
                        tracing::warn!(file = %f.display(), "skipping an unreadable sidecar record");
                        continue;
                    }
                };
                w.open_table(table)?.insert(id, bytes.as_slice())?;
                if table.name() == ASSETS.name() { assets += 1 } else { jobs += 1 }
            }
        }
        w.commit()?;
        tracing::warn!(assets, jobs, "rebuilt the metadata database from sidecar records");
        Ok(())
    }

    /// Writes the sidecar of every record that has none (a store made by a
    /// build without them).
    fn write_missing_sidecars(&self) -> Result<(), StoreError> {
        let r = self.db.begin_read()?;
        for (table, path) in [(ASSETS, 0), (JOBS, 1)] {
            let t = r.open_table(table)?;
            for e in t.iter()? {
                let (k, v) = e?;
                let id = k.value();
                if !is_id(id) {
                    continue;
                }
                let p = if path == 0 { self.asset_sidecar(id) } else { self.job_sidecar(id) };
                if !p.exists() {
                    write_durably(&p, v.value())?;
                }
            }
        }
        Ok(())
    }

    /// The data directory.
    pub fn dir(&self) -> &Path {
        &self.dir
    }

    /// The directory of a job's checkpoints.
    pub fn checkpoint_dir(&self, job: &str) -> PathBuf {
        self.dir.join("checkpoints").join(job)
    }

    fn blob_path(&self, id: &str) -> PathBuf {
        self.dir.join("blobs").join(&id[..2]).join(id)
    }

    /// Stores `bytes` as an asset of `kind` and records it; the same bytes
    /// give the same id and are stored once (the first record is kept).
    /// A blob already there is hashed, and rewritten if it does not match
    /// (a repair: the damage mark is cleared). Returns the record.
    pub fn put(
        &self,
        kind: AssetKind,
        bytes: &[u8],
        name: &str,
        parameters: serde_json::Value,
    ) -> Result<AssetRecord, StoreError> {
        self.put_new(kind, bytes, name, parameters).map(|(r, _)| r)
    }

    /// [`Store::put`], also saying whether an intact copy was there before.
    pub fn put_new(
        &self,
        kind: AssetKind,
        bytes: &[u8],
        name: &str,
        parameters: serde_json::Value,
    ) -> Result<(AssetRecord, bool), StoreError> {
        let id = content_id(kind, bytes);
        let prev = self.asset(&id)?.filter(|r| r.kind == kind);
        let path = self.blob_path(&id);
        let intact = std::fs::read(&path).is_ok_and(|b| verify(kind, &id, &b));
        if !intact {
            if path.exists() {
                tracing::warn!(id = %id, kind = kind.name(), "rewriting a damaged blob with bytes that match its id");
            }
            write_durably(&path, bytes)?;
        }
        self.damaged.lock().unwrap().remove(&id);
        if let (Some(mut r), true) = (prev.clone(), intact) {
            r.damaged = None;
            return Ok((r, true));
        }
        let rec = match prev {
            Some(r) => AssetRecord { size: bytes.len() as u64, damaged: None, ..r },
            None => AssetRecord {
                id: id.clone(),
                kind,
                name: name.to_string(),
                size: bytes.len() as u64,
                created: now_rfc3339(),
                parameters,
                damaged: None,
            },
        };
        self.put_json(ASSETS, &id, &rec)?;
        Ok((rec, false))
    }

    /// Marks `id` damaged for `reason` (module docs).
    fn mark_damaged(&self, id: &str, reason: &str) {
        let mut d = self.damaged.lock().unwrap();
        if d.insert(id.to_string(), reason.to_string()).is_none() {
            tracing::error!(id, reason, "stored asset is damaged");
        }
    }

    /// The damaged assets known now: id -> reason.
    pub fn damaged(&self) -> BTreeMap<String, String> {
        self.damaged.lock().unwrap().clone()
    }

    fn with_damage(&self, mut r: AssetRecord) -> AssetRecord {
        r.damaged = self.damaged.lock().unwrap().get(&r.id).cloned();
        r
    }

    /// Hashes the blob of record `r`: its size if it matches, else the reason.
    fn check(&self, r: &AssetRecord) -> Result<u64, String> {
        match std::fs::read(self.blob_path(&r.id)) {
            Ok(b) if verify(r.kind, &r.id, &b) => Ok(b.len() as u64),
            Ok(b) => Err(format!("its {} bytes do not hash to its id", b.len())),
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => Err("its blob is missing".into()),
            Err(e) => Err(format!("its blob cannot be read: {e}")),
        }
    }

    /// Hashes every stored blob, at most `bytes_per_second` (0: no limit),
    /// marking the damaged ones and clearing marks on blobs found intact;
    /// stops early when `stop` is set.
    pub fn scrub(&self, bytes_per_second: u64, stop: &AtomicBool) -> Result<ScrubReport, StoreError> {
        let records: Vec<AssetRecord> = self.all_json(ASSETS)?;
        let t0 = Instant::now();
        let mut rep = ScrubReport::default();
        for r in records {
            if stop.load(Ordering::Relaxed) {
                return Ok(rep);
            }
            match self.check(&r) {
                Ok(n) => {
                    rep.bytes += n;
                    self.damaged.lock().unwrap().remove(&r.id);
                }
                Err(why) => {
                    rep.bytes += r.size;
                    self.mark_damaged(&r.id, &why);
                    rep.damaged.push(r.id.clone());
                }
            }
            rep.checked += 1;
            if bytes_per_second > 0 {
                // Sleep off what the budget has not earned yet, in short
                // steps so that `stop` is seen.
                let due = Duration::from_secs_f64(rep.bytes as f64 / bytes_per_second as f64);
                while t0.elapsed() < due && !stop.load(Ordering::Relaxed) {
                    std::thread::sleep((due - t0.elapsed()).min(Duration::from_millis(50)));
                }
            }
        }
        rep.complete = true;
        Ok(rep)
    }

    /// The record of asset `id`, if any.
    pub fn asset(&self, id: &str) -> Result<Option<AssetRecord>, StoreError> {
        if !is_id(id) {
            return Ok(None);
        }
        Ok(self.get_json::<AssetRecord>(ASSETS, id)?.map(|r| self.with_damage(r)))
    }

    /// Every asset of `kind`, oldest first.
    pub fn assets(&self, kind: AssetKind) -> Result<Vec<AssetRecord>, StoreError> {
        let mut v: Vec<AssetRecord> = self
            .all_json(ASSETS)?
            .into_iter()
            .filter(|r: &AssetRecord| r.kind == kind)
            .map(|r| self.with_damage(r))
            .collect();
        v.sort_by(|a, b| a.created.cmp(&b.created).then(a.id.cmp(&b.id)));
        Ok(v)
    }

    /// The bytes of asset `id` of `kind`, verified against the id.
    pub fn read(&self, kind: AssetKind, id: &str) -> Result<Vec<u8>, StoreError> {
        match self.asset(id)? {
            Some(r) if r.kind == kind => {}
            _ => return Err(StoreError::Missing(id.to_string())),
        }
        let bytes = std::fs::read(self.blob_path(id)).map_err(|e| match e.kind() {
            std::io::ErrorKind::NotFound => {
                self.mark_damaged(id, "its blob is missing");
                StoreError::Corrupt(id.to_string())
            }
            _ => StoreError::Io(e),
        })?;
        if !verify(kind, id, &bytes) {
            self.mark_damaged(id, &format!("its {} bytes do not hash to its id", bytes.len()));
            return Err(StoreError::Corrupt(id.to_string()));
        }
        self.damaged.lock().unwrap().remove(id);
        Ok(bytes)
    }

    /// Whether asset `id` of `kind` has a record and a blob whose bytes hash
    /// to its id (hashed now; a damaged one is marked).
    pub fn has(&self, kind: AssetKind, id: &str) -> bool {
        let Ok(Some(r)) = self.asset(id) else { return false };
        if r.kind != kind {
            return false;
        }
        match self.check(&r) {
            Ok(_) => true,
            Err(why) => {
                self.mark_damaged(id, &why);
                false
            }
        }
    }

    /// Writes (inserts or replaces) a job record.
    pub fn put_job<T: Serialize>(&self, id: &str, job: &T) -> Result<(), StoreError> {
        self.put_json(JOBS, id, job)
    }

    /// A job record.
    pub fn job<T: for<'de> Deserialize<'de>>(&self, id: &str) -> Result<Option<T>, StoreError> {
        if !is_id(id) {
            return Ok(None);
        }
        self.get_json(JOBS, id)
    }

    /// Every job record.
    pub fn jobs<T: for<'de> Deserialize<'de>>(&self) -> Result<Vec<T>, StoreError> {
        self.all_json(JOBS)
    }

    /// Writes a record: its sidecar first (module docs), then the database.
    fn put_json<T: Serialize>(&self, table: TableDefinition<&str, &[u8]>, key: &str, v: &T) -> Result<(), StoreError> {
        let bytes =
            serde_json::to_vec(v).map_err(|e| StoreError::Record { key: key.into(), message: e.to_string() })?;
        if is_id(key) {
            let side = if table.name() == ASSETS.name() { self.asset_sidecar(key) } else { self.job_sidecar(key) };
            write_durably(&side, &bytes)?;
        }
        let w = self.db.begin_write()?;
        {
            let mut t = w.open_table(table)?;
            t.insert(key, bytes.as_slice())?;
        }
        w.commit()?;
        Ok(())
    }

    fn get_json<T: for<'de> Deserialize<'de>>(
        &self,
        table: TableDefinition<&str, &[u8]>,
        key: &str,
    ) -> Result<Option<T>, StoreError> {
        let r = self.db.begin_read()?;
        let t = r.open_table(table)?;
        let Some(v) = t.get(key)? else { return Ok(None) };
        serde_json::from_slice(v.value())
            .map(Some)
            .map_err(|e| StoreError::Record { key: key.into(), message: e.to_string() })
    }

    fn all_json<T: for<'de> Deserialize<'de>>(
        &self,
        table: TableDefinition<&str, &[u8]>,
    ) -> Result<Vec<T>, StoreError> {
        let r = self.db.begin_read()?;
        let t = r.open_table(table)?;
        let mut out = Vec::new();
        for e in t.iter()? {
            let (k, v) = e?;
            match serde_json::from_slice(v.value()) {
                Ok(x) => out.push(x),
                Err(e) => tracing::warn!(key = k.value(), error = %e, "skipping an unreadable record"),
            }
        }
        Ok(out)
    }
}

/// Writes `bytes` to `path`: a temporary file in the same directory, fsync,
/// rename, fsync of the directory (so the rename itself is durable).
pub fn write_durably(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let dir = path.parent().unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir)?;
    let mut tmp = tempfile::Builder::new().prefix(".tmp-").tempfile_in(dir)?;
    tmp.write_all(bytes)?;
    tmp.as_file().sync_all()?;
    tmp.persist(path).map_err(|e| e.error)?;
    std::fs::File::open(dir)?.sync_all()?;
    Ok(())
}

/// Seconds since the Unix epoch, as f64.
pub fn unix_now() -> f64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64())
}

/// The current time as RFC 3339 UTC with milliseconds.
pub fn now_rfc3339() -> String {
    rfc3339(unix_now())
}

/// `t` seconds since the Unix epoch as RFC 3339 UTC with milliseconds
/// (proleptic Gregorian; Howard Hinnant's days-to-civil algorithm).
pub fn rfc3339(t: f64) -> String {
    let ms = (t * 1000.0).round() as i64;
    let (secs, ms) = (ms.div_euclid(1000), ms.rem_euclid(1000));
    let (days, sod) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + i64::from(m <= 2);
    format!("{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}.{ms:03}Z", sod / 3600, sod / 60 % 60, sod % 60)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rfc3339_known_instants() {
        assert_eq!(rfc3339(0.0), "1970-01-01T00:00:00.000Z");
        assert_eq!(rfc3339(951_782_400.5), "2000-02-29T00:00:00.500Z");
        assert_eq!(rfc3339(1_735_689_599.0), "2024-12-31T23:59:59.000Z");
    }

    #[test]
    fn same_bytes_same_id_stored_once_and_corruption_is_detected() {
        let dir = tempfile::tempdir().unwrap();
        let s = Store::open(dir.path()).unwrap();
        let a = s.put(AssetKind::Mesh, b"v 0 0 0\n", "a.obj", serde_json::json!({})).unwrap();
        let b = s.put(AssetKind::Mesh, b"v 0 0 0\n", "b.obj", serde_json::json!({})).unwrap();
        assert_eq!(a, b, "the second put returns the first record");
        assert_eq!(s.assets(AssetKind::Mesh).unwrap().len(), 1);
        assert_eq!(s.read(AssetKind::Mesh, &a.id).unwrap(), b"v 0 0 0\n");
        assert!(s.read(AssetKind::Volume, &a.id).is_err(), "kind is part of the address");
        std::fs::write(s.blob_path(&a.id), b"v 0 0 1\n").unwrap();
        assert!(matches!(s.read(AssetKind::Mesh, &a.id), Err(StoreError::Corrupt(_))));
        drop(s);
        let s = Store::open(dir.path()).unwrap();
        assert!(s.asset(&a.id).unwrap().is_some(), "records survive reopening");
        assert!(s.asset("../../etc/passwd").unwrap().is_none());
    }

    #[test]
    fn records_have_sidecars_and_a_lost_database_is_rebuilt_from_them() {
        let dir = tempfile::tempdir().unwrap();
        let s = Store::open(dir.path()).unwrap();
        let a = s.put(AssetKind::Mesh, b"v 0 0 0\n", "a.obj", serde_json::json!({"import": {"scale": 2}})).unwrap();
        let job = "ab".repeat(32);
        s.put_job(&job, &serde_json::json!({"state": "running"})).unwrap();
        assert!(s.asset_sidecar(&a.id).exists() && s.job_sidecar(&job).exists());
        // A store from a build without sidecars gets them at open.
        std::fs::remove_file(s.asset_sidecar(&a.id)).unwrap();
        drop(s);
        let s = Store::open(dir.path()).unwrap();
        assert!(s.rebuilt().is_none());
        assert!(s.asset_sidecar(&a.id).exists());
        drop(s);
        // Garbage where the database was: rebuilt, records as they were.
        std::fs::write(dir.path().join("meta.redb"), b"not a database").unwrap();
        let s = Store::open(dir.path()).unwrap();
        assert!(s.rebuilt().is_some());
        assert_eq!(s.asset(&a.id).unwrap().unwrap(), a);
        assert_eq!(s.job::<serde_json::Value>(&job).unwrap().unwrap()["state"], "running");
    }

    #[test]
    fn a_same_size_corruption_is_found_reported_and_repaired() {
        let dir = tempfile::tempdir().unwrap();
        let s = Store::open(dir.path()).unwrap();
        let bytes = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n";
        let (a, existed) = s.put_new(AssetKind::Mesh, bytes, "a.obj", serde_json::json!({"x": 1})).unwrap();
        assert!(!existed && s.has(AssetKind::Mesh, &a.id));
        let mut bad = bytes.to_vec();
        bad[2] = b'9';
        std::fs::write(s.blob_path(&a.id), &bad).unwrap();
        // The size still matches: only the hash tells.
        assert!(!s.has(AssetKind::Mesh, &a.id), "a same-size corruption is not 'stored'");
        let r = s.asset(&a.id).unwrap().unwrap();
        assert!(r.damaged.as_deref().is_some_and(|d| d.contains("do not hash")), "{r:?}");
        assert_eq!(s.damaged().len(), 1);
        // The original bytes again: rewritten, the first record kept, the mark cleared.
        let (b, existed) = s.put_new(AssetKind::Mesh, bytes, "b.obj", serde_json::json!({})).unwrap();
        assert!(!existed, "a damaged copy is not an existing one");
        assert_eq!((b.name.as_str(), &b.parameters), ("a.obj", &serde_json::json!({"x": 1})));
        assert_eq!(b.damaged, None);
        assert_eq!(s.read(AssetKind::Mesh, &a.id).unwrap(), bytes);
        assert!(s.damaged().is_empty());
        // The scrub finds a corruption nothing has read yet, and a missing blob.
        let c = s.put(AssetKind::Mesh, b"v 2 2 2\n", "c.obj", serde_json::json!({})).unwrap();
        std::fs::write(s.blob_path(&a.id), &bad).unwrap();
        std::fs::remove_file(s.blob_path(&c.id)).unwrap();
        let stop = AtomicBool::new(false);
        let rep = s.scrub(0, &stop).unwrap();
        assert!(rep.complete && rep.checked == 2, "{rep:?}");
        let mut want = vec![a.id.clone(), c.id.clone()];
        want.sort();
        let mut got = rep.damaged.clone();
        got.sort();
        assert_eq!(got, want);
        assert!(s.damaged()[&c.id].contains("missing"));
        assert!(matches!(s.read(AssetKind::Mesh, &c.id), Err(StoreError::Corrupt(_))));
        // A rate limit is kept: 2 x 8 bytes at 64 B/s take at least 0.25 s.
        s.put(AssetKind::Mesh, b"v 2 2 2\n", "c.obj", serde_json::json!({})).unwrap();
        s.put(AssetKind::Mesh, bytes, "a.obj", serde_json::json!({})).unwrap();
        let t = Instant::now();
        let rep = s.scrub(64, &stop).unwrap();
        assert!(rep.damaged.is_empty() && s.damaged().is_empty(), "{rep:?}");
        assert!(t.elapsed() >= Duration::from_secs_f64(rep.bytes as f64 / 64.0 * 0.99), "{:?}", t.elapsed());
    }
}
