//! Vertex normals for meshes whose file gives none.
//!
//! Each triangle adds its unit face normal to each of its three vertices,
//! weighted by its area times the corner angle at that vertex, and the sum is
//! normalised. The area factor lets big faces dominate small ones; the angle
//! factor makes a long thin triangle that only touches the vertex with a sharp
//! corner count little. (Neither weight alone is fooled by one of these cases;
//! the product is the usual compromise, at the price of depending somewhat on
//! how a flat region is triangulated, which does not matter on a flat region.)
//!
//! Vertices are those of the file: a vertex the file keeps split (a hard edge)
//! gets the normal of its own faces only. For OBJ, whose single-indexing splits
//! one file position at every UV or normal seam, the sum runs over all vertices
//! at the bit-identical position ([`position_groups`]), so that UV seams do not
//! become shading creases.

use std::collections::HashMap;

use glam::{DVec3, Vec3};

/// Per vertex, the index of the first vertex with the bit-identical position
/// (`-0.0` counts as `0.0`).
pub fn position_groups(positions: &[Vec3]) -> Vec<u32> {
    let mut first: HashMap<[u32; 3], u32> = HashMap::with_capacity(positions.len());
    positions.iter().enumerate().map(|(i, p)| *first.entry(position_key(*p)).or_insert(i as u32)).collect()
}

/// The bits of a position with `-0.0` folded onto `0.0`, for exact welding.
pub(crate) fn position_key(p: Vec3) -> [u32; 3] {
    let bits = |x: f32| if x == 0.0 { 0u32 } else { x.to_bits() };
    [bits(p.x), bits(p.y), bits(p.z)]
}

/// Area-and-angle weighted unit vertex normals (see the module docs). `groups`,
/// when given, maps each vertex to the vertex whose sum it shares. A vertex no
/// triangle uses gets `+Y`; a vertex whose weighted sum cancels gets the normal of
/// its first face.
pub fn weighted_normals(positions: &[Vec3], triangles: &[[u32; 3]], groups: Option<&[u32]>) -> Vec<Vec3> {
    let n = positions.len();
    let mut sum = vec![DVec3::ZERO; n];
    let mut first_face = vec![DVec3::ZERO; n];
    let slot = |i: u32| groups.map_or(i as usize, |g| g[i as usize] as usize);
    for tri in triangles {
        let p = tri.map(|i| positions[i as usize].as_dvec3());
        let cross = (p[1] - p[0]).cross(p[2] - p[0]);
        let len = cross.length();
        if len <= 0.0 || !len.is_finite() {
            continue;
        }
        let unit = cross / len;
        let area = 0.5 * len;
        for k in 0..3 {
            let a = p[(k + 1) % 3] - p[k];
            let b = p[(k + 2) % 3] - p[k];
            let angle = a.angle_between(b);
            let s = slot(tri[k]);
            sum[s] += unit * (area * angle);
            if first_face[s] == DVec3::ZERO {
                first_face[s] = unit;
            }
        }
    }
    (0..n)
        .map(|i| {
            let s = slot(i as u32);
            let v = sum[s];
            let v = if v.length() > 1e-300 { v.normalize() } else { first_face[s] };
            if v == DVec3::ZERO { Vec3::Y } else { v.as_vec3().normalize() }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn weights_are_area_times_angle() {
        // The apex of a roof: one face on the left; on the right four thin faces
        // that together cover the same area and the same corner angle. Each right
        // face weighs a quarter of the area times its own share of the angle, so
        // the left face weighs four times the right side in all.
        let mut positions = vec![Vec3::ZERO, Vec3::new(-1.0, -1.0, 1.0), Vec3::new(-1.0, -1.0, -1.0)];
        let mut triangles = vec![[0u32, 2, 1]];
        for k in 0..5 {
            positions.push(Vec3::new(1.0, -1.0, 1.0 - 0.5 * k as f32));
        }
        for k in 0..4u32 {
            triangles.push([0, 3 + k, 4 + k]);
        }
        let normals = weighted_normals(&positions, &triangles, None);
        let left = Vec3::new(-1.0, 1.0, 0.0).normalize();
        let right = Vec3::new(1.0, 1.0, 0.0).normalize();
        let expected = (4.0 * left + right).normalize();
        assert!((normals[0] - expected).length() < 1e-5, "apex normal {:?}, expected {expected:?}", normals[0]);
        // Every other vertex belongs to one face direction only.
        assert!((normals[1] - left).length() < 1e-6);
        assert!((normals[5] - right).length() < 1e-6);
    }

    #[test]
    fn cube_corner_is_the_diagonal() {
        // Three unit squares (two triangles each) meeting at the corner (1, 1, 1).
        let c = Vec3::ONE;
        let positions = vec![
            c,
            Vec3::new(0.0, 1.0, 1.0),
            Vec3::new(0.0, 0.0, 1.0),
            Vec3::new(1.0, 0.0, 1.0),
            Vec3::new(1.0, 0.0, 0.0),
            Vec3::new(1.0, 1.0, 0.0),
            Vec3::new(0.0, 1.0, 0.0),
        ];
        // +Z face (0,1,2,3), +X face (0,3,4,5), +Y face (0,5,6,1), counter-clockwise from outside.
        let triangles = vec![[0u32, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 5], [0, 5, 6], [0, 6, 1]];
        let normals = weighted_normals(&positions, &triangles, None);
        assert!((normals[0] - Vec3::ONE.normalize()).length() < 1e-6, "{:?}", normals[0]);
    }

    #[test]
    fn groups_share_sums() {
        // Two copies of one position (a UV seam) on either side of a crease.
        let positions = vec![
            Vec3::ZERO,
            Vec3::new(1.0, 0.0, 0.0),
            Vec3::new(0.0, 0.0, -1.0),
            Vec3::ZERO,
            Vec3::new(0.0, 0.0, -1.0),
            Vec3::new(0.0, 1.0, 0.0),
        ];
        let triangles = vec![[0u32, 1, 2], [3, 4, 5]];
        let split = weighted_normals(&positions, &triangles, None);
        assert!((split[0] - Vec3::Y).length() < 1e-6);
        assert!((split[3] - Vec3::X).length() < 1e-6);
        let groups = position_groups(&positions);
        assert_eq!(groups, vec![0, 1, 2, 0, 2, 5]);
        let joined = weighted_normals(&positions, &triangles, Some(&groups));
        assert!((joined[0] - joined[3]).length() < 1e-6);
        assert!((joined[0] - Vec3::new(1.0, 1.0, 0.0).normalize()).length() < 1e-5);
    }
}
