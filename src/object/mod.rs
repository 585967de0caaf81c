//! The "object" asset: one mesh wrapped in one material over one core, with
//! everything that does not depend on view or light precomputed: per vertex
//! the core radiance `L_c` in SH over light directions and the transfer
//! matrix `M_T` for environment light. One material serves many meshes; one
//! mesh with one material and core is precomputed once.
//!
//! File: the crate's asset container ([`crate::asset`]) of kind `"OBJ "`,
//! a JSON [`Header`], then the payload, all little-endian:
//! positions `3 f32`, normals `3 f32`, surface coordinates `2 f32` (mm),
//! tangents `4 f32` per vertex; triangles `3 u32`; `L_c` coefficients
//! `bands^2 x 3 f32` per vertex (`[k][c]`); transfer matrices
//! `bands^2 x bands^2 f32` per vertex (row = local, column = object frame);
//! where `settings.core.directions = n > 0`, the `L_c` table `n^2 x 3 f32`
//! per vertex (`[node][c]`, [`crate::core::table`]), which directional
//! lights read instead of the SH.

use std::path::Path;
use std::sync::atomic::AtomicBool;
use std::time::Instant;

use glam::{Vec2, Vec3, Vec4};
use serde::{Deserialize, Serialize};

pub mod render;

use crate::asset::{self, AssetError, Reader, put_f32s, put_u32s};
use crate::core::radiance::{self, CoreError, CoreSettings};
use crate::core::transfer::{self, TransferSettings};
use crate::geom::bvh::Bvh;
use crate::mesh::Mesh;
use crate::scene::HomogeneousCore;
use crate::transport::material::Tables;

/// Kind tag of object files.
pub const KIND: &[u8; 4] = b"OBJ ";
/// Layout version this build reads and writes.
pub const VERSION: u32 = 1;
/// Largest vertex count an object file may declare.
pub const MAX_VERTICES: usize = 10_000_000;

/// Settings of the object precompute.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObjectSettings {
    /// Core radiance.
    #[serde(default)]
    pub core: CoreSettings,
    /// Transfer matrices.
    #[serde(default)]
    pub transfer: TransferSettings,
}

/// What the precompute measured.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObjectStats {
    /// Surface samples of the core radiance.
    pub samples: usize,
    /// Their spacing, mm.
    pub spacing_mm: f64,
    /// Kernel evaluations per vertex of the hierarchical sum.
    pub evals_per_vertex: f64,
    /// Shadow rays cast (core radiance + transfer).
    pub rays: u64,
    /// Wall time of the core radiance, s. Written as 0 to a file
    /// ([`ObjectAsset::encode`]): a time is not content, and with it in the
    /// hash the same inputs would give a new id on every run.
    pub core_seconds: f64,
    /// Wall time of the transfer matrices, s (0 in a file, as above).
    pub transfer_seconds: f64,
    /// Surface area, mm^2.
    #[serde(default)]
    pub area_mm2: f64,
    /// UV stretch of the surface coordinates (UV area over surface area per
    /// triangle; 1 is isometric), as measured on this mesh.
    #[serde(default)]
    pub uv_stretch: Option<crate::mesh::UvStretch>,
    /// What the core's random walks measured (the walk kernel): their count,
    /// the shell depth the core is inset by, the thin share of the body,
    /// and the core's estimated per-vertex noise.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub walk: Option<crate::core::walk::WalkStats>,
}

/// The JSON header of an object file.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Header {
    /// Content id of the material asset.
    pub material_id: String,
    /// The core below the shell; `None` (`null`) for the perfect absorber:
    /// `L_c = 0`, so frames show `f_shell` alone.
    pub core: Option<HomogeneousCore>,
    /// Settings used.
    pub settings: ObjectSettings,
    /// Vertex count.
    pub vertices: usize,
    /// Triangle count.
    pub triangles: usize,
    /// Tile of the material, mm (the surface coordinates' period).
    pub tile_mm: [f64; 2],
    /// Measurements.
    pub stats: ObjectStats,
}

/// An object asset in memory.
#[derive(Clone, Debug)]
pub struct ObjectAsset {
    /// The header.
    pub header: Header,
    /// The mesh (with its surface coordinates and tangent frames).
    pub mesh: Mesh,
    /// `L_c` coefficients `[vertex][k][c]`.
    pub core_radiance: Vec<f32>,
    /// Transfer matrices `[vertex][i][j]`.
    pub transfer: Vec<f32>,
    /// `L_c` at the direction table's nodes, `[vertex][node][c]` (empty
    /// where `settings.core.directions` is 0).
    pub core_table: Vec<f32>,
}

/// How `L_c` is read for one directional light: the SH values of its
/// direction, and where the object has a table, the table's four nodes
/// around it ([`crate::core::table::read`]).
#[derive(Clone, Debug)]
pub struct CoreLookup {
    /// `Y_k(w_l)`.
    pub sh: Vec<f64>,
    /// The nodes ([`crate::core::table::OctaTable::taps`]).
    pub table: Option<[crate::core::table::Tap; 4]>,
}

/// The settings and the mesh size an object precompute accepts.
fn check(mesh: &Mesh, settings: &ObjectSettings) -> Result<(), CoreError> {
    settings.core.validate()?;
    settings.transfer.validate()?;
    if mesh.positions.len() > MAX_VERTICES {
        return Err(CoreError::Mesh(format!("{} vertices; at most {MAX_VERTICES}", mesh.positions.len())));
    }
    if mesh.positions.is_empty() || mesh.triangles.is_empty() {
        return Err(CoreError::Mesh("no triangles".into()));
    }
    Ok(())
}

impl ObjectAsset {
    /// SH bands of `L_c`.
    pub fn core_bands(&self) -> usize {
        self.header.settings.core.bands
    }

    /// SH bands of the transfer matrices.
    pub fn transfer_bands(&self) -> usize {
        self.header.settings.transfer.bands
    }

    /// Nodes of the `L_c` table per vertex (0: none).
    pub fn core_nodes(&self) -> usize {
        self.header.settings.core.directions.pow(2)
    }

    /// How `L_c` is read for a directional light towards `w` (object frame).
    pub fn core_lookup(&self, w: glam::DVec3) -> CoreLookup {
        let n = self.header.settings.core.directions;
        CoreLookup {
            sh: crate::sh::eval_vec(self.core_bands(), w).unwrap_or_default(),
            table: (n > 0).then(|| crate::core::table::OctaTable::new(n).taps(w)),
        }
    }

    /// `L_c` of vertex `v` for the light `lookup` describes (RGB, 1/sr
    /// per unit `E_perp`; the SH's alone may be negative, the read with a
    /// table is not).
    pub fn core_at(&self, v: usize, lookup: &CoreLookup) -> [f64; 3] {
        let nk = lookup.sh.len();
        let co = &self.core_radiance[v * nk * 3..(v + 1) * nk * 3];
        let mut sh = [0.0; 3];
        for (k, y) in lookup.sh.iter().enumerate() {
            for c in 0..3 {
                sh[c] += y * co[k * 3 + c] as f64;
            }
        }
        match &lookup.table {
            None => sh,
            Some(taps) => {
                let nd = self.core_nodes();
                crate::core::table::read(&self.core_table[v * nd * 3..(v + 1) * nd * 3], taps, sh)
            }
        }
    }

    /// Precomputes an object: core radiance and transfer for `mesh` wrapped
    /// in the material `tables` (content id `material_id`) over `core`.
    pub fn precompute(
        mesh: Mesh,
        tables: &Tables,
        material_id: &str,
        core: &HomogeneousCore,
        settings: &ObjectSettings,
        progress: &(dyn Fn(f64) + Sync),
        cancel: &AtomicBool,
    ) -> Result<ObjectAsset, CoreError> {
        check(&mesh, settings)?;
        let bvh = Bvh::new(&mesh.positions, &mesh.triangles);
        let t0 = Instant::now();
        let lc = radiance::compute(&mesh, &bvh, tables, core, &settings.core, &|f| progress(0.7 * f), cancel)?;
        let core_seconds = t0.elapsed().as_secs_f64();
        let t1 = Instant::now();
        let tr = transfer::compute(&mesh, &bvh, &settings.transfer, &|f| progress(0.7 + 0.3 * f), cancel)?;
        let transfer_seconds = t1.elapsed().as_secs_f64();
        Ok(ObjectAsset {
            header: Header {
                material_id: material_id.to_string(),
                core: Some(*core),
                settings: settings.clone(),
                vertices: mesh.positions.len(),
                triangles: mesh.triangles.len(),
                tile_mm: tables.tile_mm,
                stats: ObjectStats {
                    samples: lc.samples,
                    spacing_mm: lc.spacing_mm,
                    evals_per_vertex: lc.evals_per_vertex,
                    rays: lc.rays + tr.rays,
                    core_seconds,
                    transfer_seconds,
                    area_mm2: mesh.surface_area_mm2(),
                    uv_stretch: Some(mesh.uv_stretch()),
                    walk: lc.walk,
                },
            },
            mesh,
            core_radiance: lc.coeffs,
            transfer: tr.matrices,
            core_table: lc.table,
        })
    }

    /// [`ObjectAsset::precompute`] over `core`, or
    /// [`ObjectAsset::precompute_absorber`] where `core` is `None`.
    pub fn precompute_or_absorber(
        mesh: Mesh,
        tables: &Tables,
        material_id: &str,
        core: Option<&HomogeneousCore>,
        settings: &ObjectSettings,
        progress: &(dyn Fn(f64) + Sync),
        cancel: &AtomicBool,
    ) -> Result<ObjectAsset, CoreError> {
        match core {
            Some(c) => Self::precompute(mesh, tables, material_id, c, settings, progress, cancel),
            None => Self::precompute_absorber(mesh, tables, material_id, settings, progress, cancel),
        }
    }

    /// An object over the perfect absorber: the transfer matrices of `mesh`
    /// and `L_c = 0` (shell-only frames, in which `f_shell` can be checked
    /// as an image). `settings.core` sets only the SH band count of `L_c`.
    pub fn precompute_absorber(
        mesh: Mesh,
        tables: &Tables,
        material_id: &str,
        settings: &ObjectSettings,
        progress: &(dyn Fn(f64) + Sync),
        cancel: &AtomicBool,
    ) -> Result<ObjectAsset, CoreError> {
        check(&mesh, settings)?;
        let bvh = Bvh::new(&mesh.positions, &mesh.triangles);
        let t1 = Instant::now();
        let tr = transfer::compute(&mesh, &bvh, &settings.transfer, progress, cancel)?;
        let transfer_seconds = t1.elapsed().as_secs_f64();
        Ok(ObjectAsset {
            header: Header {
                material_id: material_id.to_string(),
                core: None,
                settings: settings.clone(),
                vertices: mesh.positions.len(),
                triangles: mesh.triangles.len(),
                tile_mm: tables.tile_mm,
                stats: ObjectStats {
                    rays: tr.rays,
                    transfer_seconds,
                    area_mm2: mesh.surface_area_mm2(),
                    uv_stretch: Some(mesh.uv_stretch()),
                    ..ObjectStats::default()
                },
            },
            core_radiance: vec![0.0; mesh.positions.len() * settings.core.bands.pow(2) * 3],
            core_table: vec![0.0; mesh.positions.len() * settings.core.directions.pow(2) * 3],
            mesh,
            transfer: tr.matrices,
        })
    }

    /// Encodes the object file, without the wall times (see
    /// [`ObjectStats::core_seconds`]): the same inputs give the same bytes.
    pub fn encode(&self) -> Vec<u8> {
        let m = &self.mesh;
        let mut p = Vec::new();
        put_f32s(&mut p, m.positions.iter().flat_map(|v| v.to_array()));
        put_f32s(&mut p, m.normals.iter().flat_map(|v| v.to_array()));
        put_f32s(&mut p, m.uv_mm.iter().flat_map(|v| v.to_array()));
        put_f32s(&mut p, m.tangents.iter().flat_map(|v| v.to_array()));
        put_u32s(&mut p, m.triangles.iter().flatten().copied());
        put_f32s(&mut p, self.core_radiance.iter().copied());
        put_f32s(&mut p, self.transfer.iter().copied());
        put_f32s(&mut p, self.core_table.iter().copied());
        let mut header = self.header.clone();
        (header.stats.core_seconds, header.stats.transfer_seconds) = (0.0, 0.0);
        asset::encode(KIND, VERSION, &header, &p)
    }

    /// Decodes an object file; returns the asset and its content id.
    pub fn decode(bytes: &[u8]) -> Result<(ObjectAsset, String), AssetError> {
        let d = asset::decode::<Header>(bytes, KIND, VERSION)?;
        let h = d.header.clone();
        let bad = |m: String| AssetError::Header(m);
        h.settings.core.validate().map_err(|e| bad(e.to_string()))?;
        h.settings.transfer.validate().map_err(|e| bad(e.to_string()))?;
        if h.vertices == 0 || h.vertices > MAX_VERTICES || h.triangles == 0 || h.triangles > 4 * MAX_VERTICES {
            return Err(bad(format!("{} vertices and {} triangles are out of range", h.vertices, h.triangles)));
        }
        let (nv, nt) = (h.vertices, h.triangles);
        let mut r = Reader::new(&d.payload);
        let pos = r.f32s(nv * 3, "positions")?;
        let nrm = r.f32s(nv * 3, "normals")?;
        let uv = r.f32s(nv * 2, "uv_mm")?;
        let tan = r.f32s(nv * 4, "tangents")?;
        let tri = r.u32s(nt * 3, "triangles")?;
        let nc = h.settings.core.bands.pow(2);
        let nm = h.settings.transfer.bands.pow(2);
        let core_radiance = r.f32s(nv * nc * 3, "core radiance")?;
        let transfer = r.f32s(nv * nm * nm, "transfer")?;
        let core_table = r.f32s(nv * h.settings.core.directions.pow(2) * 3, "core table")?;
        r.finish()?;
        if [&pos, &nrm, &uv, &tan, &core_radiance, &transfer, &core_table]
            .iter()
            .any(|a| a.iter().any(|x| !x.is_finite()))
        {
            return Err(AssetError::Payload("a value is not finite".into()));
        }
        if let Some(i) = tri.iter().position(|&i| i as usize >= nv) {
            return Err(AssetError::Payload(format!("triangle index {} at {i} is out of range", tri[i])));
        }
        let mesh = Mesh {
            positions: pos.chunks_exact(3).map(Vec3::from_slice).collect(),
            normals: nrm.chunks_exact(3).map(Vec3::from_slice).collect(),
            uv_mm: uv.chunks_exact(2).map(Vec2::from_slice).collect(),
            tangents: tan.chunks_exact(4).map(Vec4::from_slice).collect(),
            triangles: tri.chunks_exact(3).map(|t| [t[0], t[1], t[2]]).collect(),
        };
        Ok((ObjectAsset { header: h, mesh, core_radiance, transfer, core_table }, d.id))
    }

    /// Writes the object file atomically; returns its content id.
    pub fn save(&self, path: &Path) -> Result<String, AssetError> {
        let bytes = self.encode();
        asset::write_atomic(path, &bytes)?;
        Ok(asset::content_id(&bytes))
    }

    /// Reads an object file.
    pub fn load(path: &Path) -> Result<(ObjectAsset, String), AssetError> {
        ObjectAsset::decode(&std::fs::read(path)?)
    }
}
