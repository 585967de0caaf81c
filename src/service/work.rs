//! What a job does, as a plain function of the store and its spec (no
//! queue, no HTTP): the material and object precomputes, their assets
//! stored and named in the result.

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::atomic::AtomicBool;

use super::jobs::{JobSpec, MeshSource};
use super::store::{AssetKind, Store, StoreError};

/// Why a job did not finish.
#[derive(Debug, thiserror::Error)]
pub enum WorkError {
    /// The cancel flag was set.
    #[error("cancelled")]
    Cancelled,
    /// The work failed; the message is for the client.
    #[error("{0}")]
    Failed(String),
}

impl From<StoreError> for WorkError {
    fn from(e: StoreError) -> Self {
        WorkError::Failed(e.to_string())
    }
}

/// Import options for a stored mesh upload (they are recorded in its parameters).
pub fn mesh_options(parameters: &serde_json::Value) -> crate::mesh::ImportOptions {
    parameters.get("import").and_then(|v| serde_json::from_value(v.clone()).ok()).unwrap_or_default()
}

/// Loads the mesh of an object job.
pub fn load_mesh(store: &Store, src: &MeshSource) -> Result<crate::mesh::Mesh, WorkError> {
    match src {
        MeshSource::Builtin(name) => crate::mesh::Builtin::from_name(name)
            .map(crate::mesh::builtin)
            .ok_or_else(|| WorkError::Failed(format!("unknown built-in mesh {name:?}"))),
        MeshSource::Asset(id) => {
            let rec = store.asset(id)?.ok_or_else(|| WorkError::Failed(format!("mesh {id} is missing")))?;
            let bytes = store.read(AssetKind::Mesh, id)?;
            let format = rec
                .parameters
                .get("format")
                .and_then(|f| serde_json::from_value(f.clone()).ok())
                .unwrap_or_else(|| crate::mesh::Format::sniff(&bytes));
            let (m, _) = crate::mesh::from_bytes(&bytes, format, &mesh_options(&rec.parameters))
                .map_err(|e| WorkError::Failed(e.to_string()))?;
            Ok(m)
        }
    }
}

/// Runs one job: reads its inputs from `store`, computes, stores the
/// results and returns them by role. `progress` gets the fraction done.
/// New assets are named after `name` (the job's name).
pub fn run(
    store: &Store,
    spec: &JobSpec,
    name: &str,
    checkpoints: &Path,
    progress: &(dyn Fn(f64) + Sync),
    cancel: &AtomicBool,
) -> Result<BTreeMap<String, String>, WorkError> {
    let mut out = BTreeMap::new();
    match spec {
        JobSpec::Material { volume, settings } => {
            let bytes = store.read(AssetKind::Volume, volume)?;
            let (vol, _) = crate::volume::format::decode(&bytes).map_err(|e| WorkError::Failed(e.to_string()))?;
            let pre = crate::transport::Precompute::new(&vol, settings.clone())
                .map_err(|e| WorkError::Failed(e.to_string()))?;
            let tables = pre
                .run_checkpointed(Some(checkpoints), &|p| progress(0.9 * p.done as f64 / p.total.max(1) as f64), cancel)
                .map_err(|e| match e {
                    crate::transport::TransportError::Cancelled => WorkError::Cancelled,
                    e => WorkError::Failed(e.to_string()),
                })?;
            let mat_bytes = tables.encode(Some(volume));
            let params = serde_json::json!({
                "volume": volume,
                "settings": settings,
                "tile_mm": tables.tile_mm,
                "events": tables.events,
            });
            let mat = store.put(AssetKind::Material, &mat_bytes, name, params)?;
            progress(0.92);
            let opts = crate::compress::Options::default();
            let c = crate::compress::compress(&tables, Some(&mat.id), &opts)
                .map_err(|e| WorkError::Failed(format!("the material was stored as {}, but {e}", mat.id)))?;
            let c_bytes = c.encode();
            let cmp = store.put(
                AssetKind::Compressed,
                &c_bytes,
                &format!("{name} (compressed)"),
                serde_json::json!({"material": mat.id, "options": opts}),
            )?;
            out.insert("material".into(), mat.id);
            out.insert("compressed".into(), cmp.id);
        }
        JobSpec::Object { mesh, material, core, settings } => {
            let m = load_mesh(store, mesh)?;
            let bytes = store.read(AssetKind::Material, material)?;
            let (tables, _, mat_id) =
                crate::transport::material::Tables::decode(&bytes).map_err(|e| WorkError::Failed(e.to_string()))?;
            let obj = crate::object::ObjectAsset::precompute(m, &tables, &mat_id, core, settings, progress, cancel)
                .map_err(|e| match e {
                    crate::core::radiance::CoreError::Cancelled => WorkError::Cancelled,
                    e => WorkError::Failed(e.to_string()),
                })?;
            let params = serde_json::json!({
                "mesh": mesh,
                "material": material,
                "core": core,
                "settings": settings,
                "vertices": obj.header.vertices,
                "triangles": obj.header.triangles,
                "stats": obj.header.stats,
            });
            let rec = store.put(AssetKind::Object, &obj.encode(), name, params)?;
            out.insert("object".into(), rec.id);
        }
    }
    progress(1.0);
    Ok(out)
}
