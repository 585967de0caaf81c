//! MikkTSpace tangents (the convention of glTF, Blender and the shaders).
//!
//! `bevy_mikktspace` computes one tangent per face corner from positions,
//! normals and `uv_mm`; `xyz` is the direction of `+u` made orthogonal to the
//! vertex normal, and `w = +1` where the UV map preserves orientation, so that
//! the bitangent `w * normal.cross(tangent.xyz)` points along `+v`.
//!
//! Corners of one vertex normally agree. Where they do not (a vertex shared by
//! a mirrored and an unmirrored part of the UV map), the vertex is split: the
//! first group of agreeing corners keeps it, each further group gets a copy with
//! the same position, normal and `uv_mm`. The per-vertex tangent is the
//! normalised mean of its group, re-orthogonalised against the normal.
//!
//! MikkTSpace's neighbour search is quadratic in the number of corners that
//! share one (position, normal, `uv_mm`): a file of one triangle repeated
//! as 16 000 separate copies took 4.8 s to import with it. Where some vertex
//! has more than [`MAX_MIKKTSPACE_VALENCE`] such corners (no mesh made for
//! display does), the tangents come instead from each corner's triangle UV
//! gradient, summed per vertex and orientation sign: linear, and the same
//! convention (`+u` orthogonalised against the normal, `w` the sign).

use std::collections::HashMap;

use bevy_mikktspace::{Geometry, TangentSpace, generate_tangents};
use glam::{Vec2, Vec3, Vec4};

/// The most corners one welded vertex (equal position, normal and `uv_mm`)
/// may have for MikkTSpace to run (module docs).
pub const MAX_MIKKTSPACE_VALENCE: usize = 1024;

/// The tangents of [`mikktspace`], and how they were made.
#[derive(Clone, Debug)]
pub struct Tangents {
    /// One per (possibly new) vertex.
    pub tangents: Vec<Vec4>,
    /// The largest number of corners at one welded vertex.
    pub max_valence: usize,
    /// Whether MikkTSpace ran (false: UV gradients, see the module docs).
    pub mikktspace: bool,
}

/// The largest number of corners that share one position, normal and
/// `uv_mm` (bit for bit, as MikkTSpace welds them).
fn max_welded_valence(positions: &[Vec3], normals: &[Vec3], uv_mm: &[Vec2], triangles: &[[u32; 3]]) -> usize {
    let mut count: HashMap<[u32; 8], usize> = HashMap::with_capacity(positions.len());
    let mut most = 0;
    for &i in triangles.iter().flatten() {
        let (p, n, u) = (positions[i as usize], normals[i as usize], uv_mm[i as usize]);
        let key = [p.x, p.y, p.z, n.x, n.y, n.z, u.x, u.y].map(f32::to_bits);
        let c = count.entry(key).or_insert(0);
        *c += 1;
        most = most.max(*c);
    }
    most
}

struct Input<'a> {
    positions: &'a [Vec3],
    normals: &'a [Vec3],
    uv_mm: &'a [Vec2],
    triangles: &'a [[u32; 3]],
    corners: Vec<Option<[f32; 4]>>,
}

impl Geometry for Input<'_> {
    fn num_faces(&self) -> usize {
        self.triangles.len()
    }
    fn num_vertices_of_face(&self, _face: usize) -> usize {
        3
    }
    fn position(&self, face: usize, vert: usize) -> [f32; 3] {
        self.positions[self.triangles[face][vert] as usize].to_array()
    }
    fn normal(&self, face: usize, vert: usize) -> [f32; 3] {
        self.normals[self.triangles[face][vert] as usize].to_array()
    }
    fn tex_coord(&self, face: usize, vert: usize) -> [f32; 2] {
        self.uv_mm[self.triangles[face][vert] as usize].to_array()
    }
    fn set_tangent(&mut self, tangent_space: Option<TangentSpace>, face: usize, vert: usize) {
        self.corners[face * 3 + vert] = tangent_space.map(|t| t.tangent_encoded());
    }
}

/// A unit vector along `t` made orthogonal to the unit `n`, or any unit vector
/// orthogonal to `n` when `t` is (nearly) parallel to it.
fn orthogonal_unit(t: Vec3, n: Vec3) -> Vec3 {
    let o = t - n * n.dot(t);
    if o.length_squared() > 1e-12 { o.normalize() } else { n.any_orthonormal_vector() }
}

/// The tangent of a triangle from its UV gradient (used where MikkTSpace gives none):
/// `dP/du`, and the orientation sign.
fn face_tangent(p: [Vec3; 3], u: [Vec2; 3]) -> (Vec3, f32) {
    let (e1, e2) = (p[1] - p[0], p[2] - p[0]);
    let (d1, d2) = (u[1] - u[0], u[2] - u[0]);
    let det = d1.perp_dot(d2);
    if det.abs() < 1e-20 || !det.is_finite() {
        return (e1, 1.0);
    }
    ((e1 * d2.y - e2 * d1.y) / det, det.signum())
}

/// Computes MikkTSpace tangents (module docs), splitting vertices whose corners
/// disagree; returns one tangent per (possibly new) vertex.
pub fn mikktspace(
    positions: &mut Vec<Vec3>,
    normals: &mut Vec<Vec3>,
    uv_mm: &mut Vec<Vec2>,
    triangles: &mut [[u32; 3]],
) -> Tangents {
    let max_valence = max_welded_valence(positions, normals, uv_mm, triangles);
    let run = max_valence <= MAX_MIKKTSPACE_VALENCE;
    let corners = if run {
        let mut input = Input { positions, normals, uv_mm, triangles, corners: vec![None; triangles.len() * 3] };
        // The crate's error type has no variants: this cannot fail.
        let _ = generate_tangents(&mut input);
        input.corners
    } else {
        vec![None; triangles.len() * 3]
    };

    // Corners per vertex (compressed rows).
    let n = positions.len();
    let mut start = vec![0usize; n + 1];
    for tri in triangles.iter() {
        for &i in tri {
            start[i as usize + 1] += 1;
        }
    }
    for i in 0..n {
        start[i + 1] += start[i];
    }
    let mut fill = start.clone();
    let mut corner_of = vec![0usize; triangles.len() * 3];
    for (t, tri) in triangles.iter().enumerate() {
        for (k, &i) in tri.iter().enumerate() {
            corner_of[fill[i as usize]] = t * 3 + k;
            fill[i as usize] += 1;
        }
    }

    let mut tangents = vec![Vec4::ZERO; n];
    // Per group: (vertex index, sum of xyz, sign).
    let mut groups: Vec<(u32, Vec3, f32)> = Vec::new();
    for v in 0..n {
        groups.clear();
        let normal = normals[v];
        for &c in &corner_of[start[v]..start[v + 1]] {
            let (t, k) = (c / 3, c % 3);
            let (dir, sign) = match corners[c] {
                Some([x, y, z, w]) if Vec3::new(x, y, z).is_finite() && Vec3::new(x, y, z).length() > 0.5 => {
                    (Vec3::new(x, y, z), if w < 0.0 { -1.0 } else { 1.0 })
                }
                _ => {
                    let tri = triangles[t];
                    face_tangent(tri.map(|i| positions[i as usize]), tri.map(|i| uv_mm[i as usize]))
                }
            };
            let dir = orthogonal_unit(dir, normal);
            // MikkTSpace's corners of one vertex agree unless the UV map
            // splits it; UV gradients differ from triangle to triangle, so
            // without MikkTSpace only the orientation sign splits a vertex.
            let found = groups.iter().position(|g| g.2 == sign && (!run || g.1.normalize_or_zero().dot(dir) > 0.999));
            let index = match found {
                Some(g) => {
                    groups[g].1 += dir;
                    groups[g].0
                }
                None => {
                    let index = if groups.is_empty() {
                        v as u32
                    } else {
                        positions.push(positions[v]);
                        normals.push(normal);
                        uv_mm.push(uv_mm[v]);
                        tangents.push(Vec4::ZERO);
                        (positions.len() - 1) as u32
                    };
                    groups.push((index, dir, sign));
                    index
                }
            };
            triangles[t][k] = index;
        }
        for &(index, sum, sign) in &groups {
            tangents[index as usize] = orthogonal_unit(sum, normal).extend(sign);
        }
        if groups.is_empty() {
            tangents[v] = normal.any_orthonormal_vector().extend(1.0);
        }
    }
    Tangents { tangents, max_valence, mikktspace: run }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn quad(uv_sign: f32) -> (Vec<Vec3>, Vec<Vec3>, Vec<Vec2>, Vec<[u32; 3]>) {
        let positions = vec![
            Vec3::new(0.0, 0.0, 0.0),
            Vec3::new(1.0, 0.0, 0.0),
            Vec3::new(1.0, 1.0, 0.0),
            Vec3::new(0.0, 1.0, 0.0),
        ];
        let uv = positions.iter().map(|p| Vec2::new(uv_sign * p.x, p.y)).collect();
        (positions, vec![Vec3::Z; 4], uv, vec![[0, 1, 2], [0, 2, 3]])
    }

    #[test]
    fn tangent_follows_u_and_sign_gives_v() {
        for sign in [1.0f32, -1.0] {
            let (mut p, mut n, mut uv, mut t) = quad(sign);
            let tangents = mikktspace(&mut p, &mut n, &mut uv, &mut t).tangents;
            assert_eq!(p.len(), 4);
            for (i, tan) in tangents.iter().enumerate() {
                assert!((tan.truncate() - Vec3::X * sign).length() < 1e-5, "sign {sign}: vertex {i} tangent {tan:?}");
                assert_eq!(tan.w, sign);
                let bitangent = tan.w * n[i].cross(tan.truncate());
                assert!((bitangent - Vec3::Y).length() < 1e-5, "bitangent {bitangent:?} should be +v = +y");
            }
        }
    }

    /// A triangle repeated past the valence limit: the UV-gradient path
    /// gives what MikkTSpace gives on one copy (a flat quad's tangent is
    /// `+u` either way), and splits nothing.
    #[test]
    fn repeated_triangles_take_the_linear_path_with_the_same_tangents() {
        let (p0, n0, uv0, t0) = quad(1.0);
        let (mut p, mut n, mut uv) = (p0.clone(), n0.clone(), uv0.clone());
        let mut t: Vec<[u32; 3]> = std::iter::repeat_n(t0[0], MAX_MIKKTSPACE_VALENCE + 1).collect();
        let out = mikktspace(&mut p, &mut n, &mut uv, &mut t);
        assert!(!out.mikktspace);
        assert_eq!(out.max_valence, MAX_MIKKTSPACE_VALENCE + 1);
        assert_eq!(p.len(), 4, "nothing split");
        let (mut p1, mut n1, mut uv1, mut t1) = (p0, n0, uv0, vec![t0[0]]);
        let one = mikktspace(&mut p1, &mut n1, &mut uv1, &mut t1);
        assert!(one.mikktspace);
        for i in 0..3 {
            assert!(
                (out.tangents[i] - one.tangents[i]).length() < 1e-5,
                "{:?} vs {:?}",
                out.tangents[i],
                one.tangents[i]
            );
        }
    }

    #[test]
    fn vertex_between_mirrored_halves_is_split() {
        // Two quads side by side sharing the middle column; the right one's UVs are
        // mirrored in u, so the shared vertices need two tangents each.
        let positions: Vec<Vec3> = (0..6).map(|i| Vec3::new((i % 3) as f32, (i / 3) as f32, 0.0)).collect();
        let mut uv: Vec<Vec2> = positions.iter().map(|p| Vec2::new(1.0 - (p.x - 1.0).abs(), p.y)).collect();
        let mut normals = vec![Vec3::Z; 6];
        let mut p = positions.clone();
        let mut t = vec![[0u32, 1, 4], [0, 4, 3], [1, 2, 5], [1, 5, 4]];
        let tangents = mikktspace(&mut p, &mut normals, &mut uv, &mut t).tangents;
        assert_eq!(p.len(), 8, "the two middle vertices split");
        for (k, tri) in t.iter().enumerate() {
            let want = if k < 2 { 1.0 } else { -1.0 };
            for &i in tri {
                assert_eq!(tangents[i as usize].w, want, "triangle {k}");
                assert!((tangents[i as usize].truncate() - Vec3::X * want).length() < 1e-5);
            }
        }
    }
}
