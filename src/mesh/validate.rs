//! The [`Mesh`] invariants, and measures every consumer wants (area, bounds,
//! enclosed volume, edge topology).

use std::collections::HashMap;

use glam::Vec3;

use super::normals::position_key;
use super::{Mesh, MeshError, UvStretch};

/// Tolerance on unit lengths (normals, tangents) and on tangent-normal orthogonality.
pub const UNIT_TOLERANCE: f32 = 1e-3;

/// Relative area below which a triangle counts as degenerate: twice its area
/// at most this times the squared bounding-box diagonal.
pub const DEGENERATE_RELATIVE_AREA: f64 = 1e-12;

/// Whether triangle `t` repeats a vertex or has (near) zero area, relative to
/// the squared bounding-box diagonal `diag2` (mm^2).
pub(crate) fn is_degenerate(positions: &[Vec3], t: [u32; 3], diag2: f64) -> bool {
    if t[0] == t[1] || t[1] == t[2] || t[0] == t[2] {
        return true;
    }
    let p = t.map(|i| positions[i as usize].as_dvec3());
    let twice_area = (p[1] - p[0]).cross(p[2] - p[0]).length();
    // Written so that a NaN area counts as degenerate.
    twice_area.partial_cmp(&(DEGENERATE_RELATIVE_AREA * diag2)) != Some(std::cmp::Ordering::Greater)
}

/// Edge topology after welding vertices at bit-identical positions (so that UV
/// and normal seams do not count as holes).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Topology {
    /// Distinct edges.
    pub edges: usize,
    /// Edges used by one triangle only (holes, open borders).
    pub boundary_edges: usize,
    /// Edges used by three or more triangles.
    pub non_manifold_edges: usize,
    /// Edges used by exactly two triangles that traverse it the same way (inconsistent winding).
    pub inconsistent_edges: usize,
}

impl Topology {
    /// Closed, two-manifold and consistently oriented: every edge used by exactly two
    /// triangles in opposite directions.
    pub fn is_watertight(&self) -> bool {
        self.edges > 0 && self.boundary_edges == 0 && self.non_manifold_edges == 0 && self.inconsistent_edges == 0
    }
}

impl Mesh {
    /// Checks the invariants of the type docs: equal array lengths, indices in
    /// range, finite values, unit normals and tangents (within
    /// [`UNIT_TOLERANCE`]), tangents orthogonal to normals, `w = +-1`, and no
    /// degenerate triangle.
    pub fn validate(&self) -> Result<(), MeshError> {
        self.validate_named("mesh")
    }

    /// [`Mesh::validate`], naming the mesh `label` in the error.
    pub fn validate_named(&self, label: &str) -> Result<(), MeshError> {
        let err = |element: String, rule: String| MeshError::Invalid { file: label.to_string(), element, rule };
        let n = self.positions.len();
        for (name, len) in
            [("normals", self.normals.len()), ("uv_mm", self.uv_mm.len()), ("tangents", self.tangents.len())]
        {
            if len != n {
                return Err(err("arrays".into(), format!("{name} has {len} entries, positions {n}")));
            }
        }
        if self.triangles.is_empty() {
            return Err(MeshError::NoTriangles { file: label.to_string(), detail: String::new() });
        }
        for i in 0..n {
            let (p, nm, uv, t) = (self.positions[i], self.normals[i], self.uv_mm[i], self.tangents[i]);
            let non_finite = |attribute, value: String| MeshError::NonFinite {
                file: label.to_string(),
                vertex: i,
                attribute,
                value,
            };
            if !p.is_finite() {
                return Err(non_finite("position", format!("{p:?}")));
            }
            if !nm.is_finite() {
                return Err(non_finite("normal", format!("{nm:?}")));
            }
            if !uv.is_finite() {
                return Err(non_finite("texture coordinate", format!("{uv:?}")));
            }
            if !t.is_finite() {
                return Err(non_finite("tangent", format!("{t:?}")));
            }
            if (nm.length() - 1.0).abs() > UNIT_TOLERANCE {
                return Err(err(format!("vertex {i}"), format!("normal {nm:?} must be unit length")));
            }
            let txyz = t.truncate();
            if (txyz.length() - 1.0).abs() > UNIT_TOLERANCE {
                return Err(err(format!("vertex {i}"), format!("tangent {t:?} must be unit length")));
            }
            if txyz.dot(nm).abs() > UNIT_TOLERANCE {
                return Err(err(format!("vertex {i}"), format!("tangent {t:?} must be orthogonal to normal {nm:?}")));
            }
            if t.w != 1.0 && t.w != -1.0 {
                return Err(err(format!("vertex {i}"), format!("tangent sign w = {} must be +1 or -1", t.w)));
            }
        }
        let (lo, hi) = self.bounds_mm();
        let diag2 = (hi - lo).as_dvec3().length_squared();
        for (k, tri) in self.triangles.iter().enumerate() {
            if let Some(&i) = tri.iter().find(|&&i| i as usize >= n) {
                return Err(MeshError::IndexOutOfRange {
                    file: label.to_string(),
                    location: format!("triangle {k}"),
                    index: i as i64,
                    vertex_count: n,
                });
            }
            if is_degenerate(&self.positions, *tri, diag2) {
                return Err(err(
                    format!("triangle {k}"),
                    format!("{tri:?} is degenerate (repeated vertex or zero area)"),
                ));
            }
        }
        Ok(())
    }

    /// Axis-aligned bounding box (min, max), mm.
    pub fn bounds_mm(&self) -> (Vec3, Vec3) {
        let (lo, hi) = super::assemble::bounds(&self.positions);
        (lo.as_vec3(), hi.as_vec3())
    }

    /// Total surface area, mm^2.
    pub fn surface_area_mm2(&self) -> f64 {
        self.triangles
            .iter()
            .map(|t| {
                let p = t.map(|i| self.positions[i as usize].as_dvec3());
                0.5 * (p[1] - p[0]).cross(p[2] - p[0]).length()
            })
            .sum()
    }

    /// Enclosed volume by the divergence theorem, mm^3: positive for a closed mesh
    /// with outward (counter-clockwise from outside) triangles; meaningless for an
    /// open one.
    pub fn signed_volume_mm3(&self) -> f64 {
        // Relative to the centre of the bounds, to keep the sum well conditioned.
        let (lo, hi) = self.bounds_mm();
        let c = ((lo + hi) * 0.5).as_dvec3();
        self.triangles
            .iter()
            .map(|t| {
                let p = t.map(|i| self.positions[i as usize].as_dvec3() - c);
                p[0].dot(p[1].cross(p[2])) / 6.0
            })
            .sum()
    }

    /// The unit bitangent of vertex `i`, along `+v`: `tangent.w * normal.cross(tangent.xyz)`.
    pub fn bitangent(&self, i: usize) -> Vec3 {
        let t = self.tangents[i];
        t.w * self.normals[i].cross(t.truncate())
    }

    /// The per-triangle stretch of `uv_mm` (the same measure as [`super::ImportReport::stretch`]).
    pub fn uv_stretch(&self) -> UvStretch {
        super::uv::measure_stretch(&self.positions, &self.uv_mm, &self.triangles).0
    }

    /// Edge topology, welding bit-identical positions ([`Topology`]).
    pub fn topology(&self) -> Topology {
        let groups = super::normals::position_groups(&self.positions);
        // Undirected edge (a < b) -> (uses, uses in the a -> b direction).
        let mut edges: HashMap<(u32, u32), (u32, u32)> = HashMap::with_capacity(self.triangles.len() * 2);
        for t in &self.triangles {
            let w = t.map(|i| groups[i as usize]);
            for k in 0..3 {
                let (a, b) = (w[k], w[(k + 1) % 3]);
                if a == b {
                    continue;
                }
                let e = edges.entry((a.min(b), a.max(b))).or_insert((0, 0));
                e.0 += 1;
                if a < b {
                    e.1 += 1;
                }
            }
        }
        let mut topo = Topology { edges: edges.len(), ..Topology::default() };
        for &(uses, forward) in edges.values() {
            match uses {
                1 => topo.boundary_edges += 1,
                2 if forward != 1 => topo.inconsistent_edges += 1,
                2 => {}
                _ => topo.non_manifold_edges += 1,
            }
        }
        topo
    }

    /// Whether two vertices are at the bit-identical position (a seam split).
    pub fn same_position(&self, a: usize, b: usize) -> bool {
        position_key(self.positions[a]) == position_key(self.positions[b])
    }
}
