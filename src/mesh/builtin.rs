//! Meshes made in code, in mm, +Y up, run through the same assembly as files
//! (so their normals, `uv_mm`, tangents and report mean the same).
//!
//! - [`slab`]: a flat square patch in the XZ plane facing +Y, centred on the
//!   origin, with `uv_mm = (x, -z)` (mm directly, stretch exactly 1; `u x v` is
//!   +Y, so w = +1): the geometry of the slab reference renderer.
//! - [`uv_sphere`]: latitude-longitude sphere, `u = longitude / 2 pi`,
//!   `v = 1 - colatitude / pi` (v up), scaled once to mm; stretch `2 / (pi sin theta)`.
//! - [`torus`]: around the Y axis, `u` along the major circle, `v` along the minor
//!   one, both 0..1, scaled once to mm: valid, but stretched (inner side compressed).
//! - [`organic_shape`]: a geodesic icosphere displaced by smooth low-frequency
//!   noise (a sum of seeded random plane waves on the unit sphere), star-shaped and
//!   so embedded, without normals or UVs: the assembly computes normals and the
//!   automatic charts ([`super::uv`]).
//!
//! All closed ones are watertight (every edge shared by two triangles once
//! coincident seam copies are welded: seam columns copy their twin's position
//! bit for bit) and counter-clockwise seen from outside.

use std::collections::HashMap;
use std::f64::consts::PI;

use glam::{DVec3, Vec2, Vec3};

use super::assemble::{RawMesh, finish};
use super::{ImportOptions, ImportReport, Mesh, MeshError};

/// The built-in meshes, by their scene-file names.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Builtin {
    /// [`slab`] with its defaults: 20 mm square, 16 x 16 cells.
    Slab,
    /// [`uv_sphere`] with its defaults: radius 20 mm, 64 rings, 128 segments.
    Sphere,
    /// [`torus`] with its defaults: radii 20 and 8 mm, 160 x 62 segments (10 143 vertices).
    Torus,
    /// [`organic_shape`] with its defaults: 50 mm across, frequency 58, seed 1 (about 35k vertices).
    Shape,
}

impl Builtin {
    /// Every built-in.
    pub const ALL: [Builtin; 4] = [Builtin::Slab, Builtin::Sphere, Builtin::Torus, Builtin::Shape];

    /// The scene-file name ("slab", "sphere", "torus", "shape").
    pub fn name(self) -> &'static str {
        match self {
            Builtin::Slab => "slab",
            Builtin::Sphere => "sphere",
            Builtin::Torus => "torus",
            Builtin::Shape => "shape",
        }
    }

    /// The built-in of that name, if any.
    pub fn from_name(name: &str) -> Option<Builtin> {
        Builtin::ALL.into_iter().find(|b| b.name() == name)
    }

    /// The mesh with default parameters, and its report.
    pub fn mesh_with_report(self) -> (Mesh, ImportReport) {
        let made = match self {
            Builtin::Slab => slab(20.0, 16),
            Builtin::Sphere => uv_sphere(20.0, 64, 128),
            Builtin::Torus => torus(20.0, 8.0, 160, 62),
            Builtin::Shape => organic_shape(50.0, 58, 1),
        };
        // The defaults are fixed and tested; failing here is a bug in this file.
        made.expect("built-in mesh defaults are valid")
    }

    /// The mesh with default parameters.
    pub fn mesh(self) -> Mesh {
        self.mesh_with_report().0
    }
}

/// The built-in mesh with default parameters ([`Builtin::mesh`]).
pub fn builtin(which: Builtin) -> Mesh {
    which.mesh()
}

fn check_length(name: &'static str, value: f32) -> Result<f64, MeshError> {
    if value.is_finite() && (1e-3..=1e5).contains(&value) {
        Ok(value as f64)
    } else {
        Err(MeshError::InvalidOption { name, value: value.to_string(), rule: "must be finite, within [1e-3, 1e5] mm" })
    }
}

fn check_count(name: &'static str, value: u32, min: u32) -> Result<usize, MeshError> {
    if (min..=4096).contains(&value) {
        Ok(value as usize)
    } else {
        Err(MeshError::InvalidOption {
            name,
            value: value.to_string(),
            rule: "segment counts must be within the built-in's minimum and 4096",
        })
    }
}

fn make(name: &str, raw: RawMesh) -> Result<(Mesh, ImportReport), MeshError> {
    let label = format!("built-in {name}");
    let mut report = ImportReport::new(&label, None);
    let mesh = finish(raw, &ImportOptions::default(), &label, &mut report)?;
    Ok((mesh, report))
}

/// A flat square patch `size_mm` wide in the XZ plane, facing +Y, centred on the
/// origin, `cells` x `cells` quads; `uv_mm = (x, -z)` (module docs).
pub fn slab(size_mm: f32, cells: u32) -> Result<(Mesh, ImportReport), MeshError> {
    let size = check_length("slab size_mm", size_mm)?;
    let n = check_count("slab cells", cells, 1)?;
    let coord = |k: usize| (size * (k as f64 / n as f64 - 0.5)) as f32;
    let mut raw = RawMesh { uv_in_mm: true, ..RawMesh::default() };
    let mut uvs = Vec::new();
    for j in 0..=n {
        for i in 0..=n {
            let p = Vec3::new(coord(i), 0.0, coord(j));
            raw.positions.push(p);
            uvs.push(Vec2::new(p.x, -p.z));
        }
    }
    let id = |i: usize, j: usize| (j * (n + 1) + i) as u32;
    for j in 0..n {
        for i in 0..n {
            // (x0,z0) -> (x0,z1) -> (x1,z1) is counter-clockwise seen from +Y.
            let (a, b, c, d) = (id(i, j), id(i, j + 1), id(i + 1, j + 1), id(i + 1, j));
            raw.triangles.push([a, b, c]);
            raw.triangles.push([a, c, d]);
        }
    }
    raw.normals = Some(vec![Vec3::Y; raw.positions.len()]);
    raw.uvs = Some(uvs);
    make("slab", raw)
}

/// A latitude-longitude sphere of `radius_mm` centred on the origin: `rings`
/// bands from the +Y pole to the -Y pole, `segments` around (module docs).
pub fn uv_sphere(radius_mm: f32, rings: u32, segments: u32) -> Result<(Mesh, ImportReport), MeshError> {
    let r = check_length("sphere radius_mm", radius_mm)?;
    let rings = check_count("sphere rings", rings, 2)?;
    let segs = check_count("sphere segments", segments, 3)?;
    let dir = |theta: f64, phi: f64| DVec3::new(theta.sin() * phi.cos(), theta.cos(), -theta.sin() * phi.sin());
    let mut positions = Vec::new();
    let mut normals = Vec::new();
    let mut uvs = Vec::new();
    for j in 0..=rings {
        let theta = PI * j as f64 / rings as f64;
        for i in 0..=segs {
            let phi = 2.0 * PI * (i % segs) as f64 / segs as f64;
            let (d, u) = match j {
                0 => (DVec3::Y, (i as f64 + 0.5) / segs as f64),
                _ if j == rings => (-DVec3::Y, (i as f64 + 0.5) / segs as f64),
                _ => (dir(theta, phi), i as f64 / segs as f64),
            };
            positions.push((d * r).as_vec3());
            normals.push(d.as_vec3());
            uvs.push(Vec2::new(u as f32, (1.0 - j as f64 / rings as f64) as f32));
        }
    }
    let id = |j: usize, i: usize| (j * (segs + 1) + i) as u32;
    let mut triangles = Vec::new();
    for j in 0..rings {
        for i in 0..segs {
            let (a, b, c, d) = (id(j, i), id(j + 1, i), id(j + 1, i + 1), id(j, i + 1));
            if j == 0 {
                triangles.push([a, b, c]);
            } else if j == rings - 1 {
                triangles.push([a, b, d]);
            } else {
                triangles.push([a, b, c]);
                triangles.push([a, c, d]);
            }
        }
    }
    make("sphere", RawMesh { positions, normals: Some(normals), uvs: Some(uvs), triangles, ..RawMesh::default() })
}

/// A torus around the Y axis centred on the origin: major radius `major_mm`
/// (centre of the tube), minor radius `minor_mm` (the tube), `major_segments`
/// x `minor_segments` quads; `(major + 1) (minor + 1)` vertices with the seams.
pub fn torus(
    major_mm: f32,
    minor_mm: f32,
    major_segments: u32,
    minor_segments: u32,
) -> Result<(Mesh, ImportReport), MeshError> {
    let big = check_length("torus major_mm", major_mm)?;
    let small = check_length("torus minor_mm", minor_mm)?;
    if small >= big {
        return Err(MeshError::InvalidOption {
            name: "torus minor_mm",
            value: minor_mm.to_string(),
            rule: "must be less than major_mm (a ring torus)",
        });
    }
    let nu = check_count("torus major_segments", major_segments, 3)?;
    let nv = check_count("torus minor_segments", minor_segments, 3)?;
    // Seam vertices (i = nu or j = nv) copy their twins' values exactly.
    let mut ring_pos = vec![Vec3::ZERO; nu * nv];
    let mut ring_nrm = vec![Vec3::ZERO; nu * nv];
    for i in 0..nu {
        let phi = 2.0 * PI * i as f64 / nu as f64;
        for j in 0..nv {
            let theta = 2.0 * PI * j as f64 / nv as f64;
            let n = DVec3::new(theta.cos() * phi.cos(), theta.sin(), -theta.cos() * phi.sin());
            let centre = DVec3::new(phi.cos(), 0.0, -phi.sin()) * big;
            ring_pos[i * nv + j] = (centre + n * small).as_vec3();
            ring_nrm[i * nv + j] = n.as_vec3();
        }
    }
    let mut raw = RawMesh::default();
    let (mut normals, mut uvs) = (Vec::new(), Vec::new());
    for i in 0..=nu {
        for j in 0..=nv {
            let k = (i % nu) * nv + (j % nv);
            raw.positions.push(ring_pos[k]);
            normals.push(ring_nrm[k]);
            uvs.push(Vec2::new(i as f32 / nu as f32, j as f32 / nv as f32));
        }
    }
    let id = |i: usize, j: usize| (i * (nv + 1) + j) as u32;
    for i in 0..nu {
        for j in 0..nv {
            let (a, b, c, d) = (id(i, j), id(i + 1, j), id(i + 1, j + 1), id(i, j + 1));
            raw.triangles.push([a, b, c]);
            raw.triangles.push([a, c, d]);
        }
    }
    raw.normals = Some(normals);
    raw.uvs = Some(uvs);
    make("torus", raw)
}

/// SplitMix64: a tiny, well-mixed, seeded generator (enough for a shape's noise).
struct SplitMix(u64);

impl SplitMix {
    fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    /// Uniform on the unit sphere.
    fn direction(&mut self) -> DVec3 {
        let z = 2.0 * self.unit() - 1.0;
        let a = 2.0 * PI * self.unit();
        let s = (1.0 - z * z).max(0.0).sqrt();
        DVec3::new(s * a.cos(), s * a.sin(), z)
    }
}

/// The radial function of [`organic_shape`] on the unit sphere: 1 plus a sum of
/// six plane waves `a sin(f w.d + p)` with random directions `w`, frequencies
/// `f` in [1, 3] and amplitudes `a` in [0.05, 0.1], so it stays within [0.4, 1.6]:
/// the surface is a graph over the sphere (star-shaped), so it cannot
/// intersect itself and every triangle keeps the sphere's outward orientation.
fn radial(seed: u64) -> impl Fn(DVec3) -> f64 {
    let mut rng = SplitMix(seed ^ 0x5EED_0F5A_7E5E_ED00);
    let waves: Vec<(DVec3, f64, f64, f64)> = (0..6)
        .map(|_| (rng.direction(), 1.0 + 2.0 * rng.unit(), 0.05 + 0.05 * rng.unit(), 2.0 * PI * rng.unit()))
        .collect();
    move |d| 1.0 + waves.iter().map(|&(w, f, a, p)| a * (f * w.dot(d) + p).sin()).sum::<f64>()
}

/// The 12 vertices and 20 outward faces of the icosahedron (vertices on the unit sphere).
fn icosahedron() -> (Vec<DVec3>, Vec<[usize; 3]>) {
    let g = (1.0 + 5f64.sqrt()) / 2.0;
    let mut v = Vec::new();
    for (a, b) in [(1.0, g), (-1.0, g), (1.0, -g), (-1.0, -g)] {
        v.push(DVec3::new(0.0, a, b));
        v.push(DVec3::new(a, b, 0.0));
        v.push(DVec3::new(b, 0.0, a));
    }
    // Edges have length 2; faces are the triples of mutual neighbours.
    let near = |i: usize, j: usize| (v[i].distance(v[j]) - 2.0).abs() < 1e-9;
    let mut faces = Vec::new();
    for i in 0..12 {
        for j in i + 1..12 {
            for k in j + 1..12 {
                if near(i, j) && near(j, k) && near(i, k) {
                    let outward = (v[j] - v[i]).cross(v[k] - v[i]).dot(v[i] + v[j] + v[k]) > 0.0;
                    faces.push(if outward { [i, j, k] } else { [i, k, j] });
                }
            }
        }
    }
    (v.into_iter().map(|p| p.normalize()).collect(), faces)
}

/// A closed organic blob `diameter_mm` across (largest bounding-box side): a
/// geodesic icosphere of `frequency` (10 f^2 + 2 vertices before the chart
/// splits) displaced radially by smooth seeded noise (six plane waves); normals and
/// `uv_mm` are built by the assembly (module docs).
pub fn organic_shape(diameter_mm: f32, frequency: u32, seed: u64) -> Result<(Mesh, ImportReport), MeshError> {
    let diameter = check_length("shape diameter_mm", diameter_mm)?;
    let f = check_count("shape frequency", frequency, 1)?;
    if f > 700 {
        return Err(MeshError::InvalidOption {
            name: "shape frequency",
            value: frequency.to_string(),
            rule: "at most 700 (10 f^2 + 2 vertices must stay under 10 million)",
        });
    }
    let (corners, faces) = icosahedron();
    let radius = radial(seed);
    // A grid point of a face, keyed by its barycentric weights on the icosahedron's
    // vertices (sorted), so that points on shared edges are made once.
    let mut index: HashMap<[(usize, usize); 3], u32> = HashMap::new();
    let mut directions: Vec<DVec3> = Vec::new();
    let mut triangles = Vec::new();
    for face in &faces {
        let mut grid = vec![0u32; (f + 1) * (f + 2) / 2];
        let at = |i: usize, j: usize| i * (2 * f + 3 - i) / 2 + j;
        for i in 0..=f {
            for j in 0..=f - i {
                let mut key = [(face[0], f - i - j), (face[1], i), (face[2], j)];
                key.sort_unstable();
                for e in key.iter_mut() {
                    if e.1 == 0 {
                        *e = (usize::MAX, 0);
                    }
                }
                key.sort_unstable();
                let id = *index.entry(key).or_insert_with(|| {
                    let p: DVec3 = key.iter().filter(|e| e.1 > 0).map(|&(c, w)| corners[c] * w as f64).sum();
                    directions.push(p.normalize());
                    (directions.len() - 1) as u32
                });
                grid[at(i, j)] = id;
            }
        }
        for i in 0..f {
            for j in 0..f - i {
                triangles.push([grid[at(i, j)], grid[at(i + 1, j)], grid[at(i, j + 1)]]);
                if i + j + 1 < f {
                    triangles.push([grid[at(i + 1, j)], grid[at(i + 1, j + 1)], grid[at(i, j + 1)]]);
                }
            }
        }
    }
    let points: Vec<DVec3> = directions.iter().map(|&d| d * radius(d)).collect();
    let (mut lo, mut hi) = (DVec3::splat(f64::INFINITY), DVec3::splat(f64::NEG_INFINITY));
    for p in &points {
        lo = lo.min(*p);
        hi = hi.max(*p);
    }
    let scale = diameter / (hi - lo).max_element();
    let centre = (lo + hi) * 0.5;
    let positions = points.iter().map(|p| ((*p - centre) * scale).as_vec3()).collect();
    make("shape", RawMesh { positions, triangles, ..RawMesh::default() })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn icosahedron_is_closed_and_outward() {
        let (v, faces) = icosahedron();
        assert_eq!((v.len(), faces.len()), (12, 20));
        let volume: f64 = faces.iter().map(|f| v[f[0]].dot(v[f[1]].cross(v[f[2]])) / 6.0).sum();
        // Unit-circumradius icosahedron: volume 2.53615.
        assert!((volume - 2.536_150_5).abs() < 1e-5, "volume {volume}");
    }

    #[test]
    fn geodesic_counts() {
        let (mesh, report) = organic_shape(50.0, 4, 7).unwrap();
        assert_eq!(report.file_vertices, 10 * 16 + 2);
        assert_eq!(mesh.triangles.len(), 20 * 16);
        assert!(mesh.topology().is_watertight(), "{:?}", mesh.topology());
    }

    #[test]
    fn bad_parameters_are_refused() {
        assert!(matches!(slab(f32::NAN, 4), Err(MeshError::InvalidOption { .. })));
        assert!(matches!(uv_sphere(10.0, 1, 8), Err(MeshError::InvalidOption { .. })));
        assert!(matches!(torus(5.0, 8.0, 16, 8), Err(MeshError::InvalidOption { .. })));
        assert!(matches!(organic_shape(50.0, 100_000, 1), Err(MeshError::InvalidOption { .. })));
        assert_eq!(Builtin::from_name("torus"), Some(Builtin::Torus));
        assert_eq!(serde_json::to_string(&Builtin::Shape).unwrap(), "\"shape\"");
    }
}
