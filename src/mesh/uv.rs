//! Surface coordinates: UV areas and stretch, and the automatic charts for
//! meshes without UVs.
//!
//! # Automatic charts (six-axis planar projection)
//! Each triangle is assigned to one of six charts by the dominant axis of its
//! geometric face normal `n` (the axis `a` with the largest `|n_a|`, the first
//! one on ties, and the sign of `n_a`). Within a chart, `uv_mm` is the planar
//! projection of the position onto the other two axes, in mm directly (no scale
//! factor), oriented so that every projected triangle is counter-clockwise
//! (`u x v` = the chart's axis, so tangent sign w = +1 everywhere):
//!
//! | chart | u    | v    |
//! |-------|------|------|
//! | +X    | -z   | y    |
//! | -X    | z    | y    |
//! | +Y    | x    | -z   |
//! | -Y    | x    | z    |
//! | +Z    | x    | y    |
//! | -Z    | -x   | y    |
//!
//! (+Y matches the built-in slab's `uv_mm = (x, -z)`.) A triangle's UV area is
//! its area times `|n_a|`, so its stretch ratio (UV area over area) is `|n_a|`,
//! in `[1/sqrt 3, 1]`: 1 on faces square to an axis, down to 0.577 on faces
//! along a cube diagonal. Equivalently the material looks stretched by up to
//! `1/|n_a| <= sqrt 3` along the direction of steepest tilt.
//!
//! Every triangle lies in exactly one chart, so it maps exactly once and no UV
//! area is counted twice. A vertex used by triangles of several charts is split
//! into one copy per chart: the copies keep the identical position and normal,
//! so the geometry never cracks, but `uv_mm` jumps across the chart boundary.
//!
//! # Seams, honestly
//! Chart boundaries follow triangle edges wherever the dominant axis changes: on
//! a curved surface they are jagged lines near the 45-degree directions. Across
//! a boundary the material's tile pattern is discontinuous (it is not shifted to
//! match) and the tangent frame turns by 90 degrees or flips between axes. A
//! material with visible mesostructure shows these seams; a shader may hide them
//! by blending charts (triplanar-style), which this module does not do.

use glam::{DVec2, DVec3, Vec2, Vec3};

use super::UvStretch;

/// One of the six automatic charts: the dominant axis of a face normal and its sign.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Chart {
    /// Faces facing +X.
    PosX,
    /// Faces facing -X.
    NegX,
    /// Faces facing +Y (up).
    PosY,
    /// Faces facing -Y.
    NegY,
    /// Faces facing +Z.
    PosZ,
    /// Faces facing -Z.
    NegZ,
}

impl Chart {
    /// All six, in index order.
    pub const ALL: [Chart; 6] = [Chart::PosX, Chart::NegX, Chart::PosY, Chart::NegY, Chart::PosZ, Chart::NegZ];

    /// The chart of a face with (not necessarily unit) normal `n`: the axis with
    /// the largest `|n_a|` (the first on ties) and its sign.
    pub fn of_normal(n: DVec3) -> Chart {
        let a = n.abs();
        if a.x >= a.y && a.x >= a.z {
            if n.x >= 0.0 { Chart::PosX } else { Chart::NegX }
        } else if a.y >= a.z {
            if n.y >= 0.0 { Chart::PosY } else { Chart::NegY }
        } else if n.z >= 0.0 {
            Chart::PosZ
        } else {
            Chart::NegZ
        }
    }

    /// Index 0..6 in [`Chart::ALL`] order.
    pub fn index(self) -> usize {
        self as usize
    }

    /// The chart's planar projection of a position (mm) to `uv_mm` (see the table in the module docs).
    pub fn project(self, p: Vec3) -> Vec2 {
        match self {
            Chart::PosX => Vec2::new(-p.z, p.y),
            Chart::NegX => Vec2::new(p.z, p.y),
            Chart::PosY => Vec2::new(p.x, -p.z),
            Chart::NegY => Vec2::new(p.x, p.z),
            Chart::PosZ => Vec2::new(p.x, p.y),
            Chart::NegZ => Vec2::new(-p.x, p.y),
        }
    }
}

/// Builds the automatic charts (module docs): assigns every triangle to a
/// chart, splits vertices shared by several charts (appending copies with the
/// same position and normal) and returns `uv_mm` for the new vertex list.
pub fn auto_charts(positions: &mut Vec<Vec3>, normals: &mut Vec<Vec3>, triangles: &mut [[u32; 3]]) -> Vec<Vec2> {
    const NONE: u32 = u32::MAX;
    let n = positions.len();
    // Per original vertex, its copy in each chart (the first chart used keeps the original index).
    let mut copies = vec![[NONE; 6]; n];
    let mut claimed = vec![false; n];
    let mut uv_mm = vec![Vec2::ZERO; n];
    for tri in triangles.iter_mut() {
        let p = tri.map(|i| positions[i as usize].as_dvec3());
        let chart = Chart::of_normal((p[1] - p[0]).cross(p[2] - p[0]));
        let c = chart.index();
        for i in tri.iter_mut() {
            let v = *i as usize;
            let slot = copies[v][c];
            if slot != NONE {
                *i = slot;
                continue;
            }
            let new = if !claimed[v] {
                claimed[v] = true;
                v as u32
            } else {
                positions.push(positions[v]);
                normals.push(normals[v]);
                uv_mm.push(Vec2::ZERO);
                (positions.len() - 1) as u32
            };
            uv_mm[new as usize] = chart.project(positions[v]);
            copies[v][c] = new;
            *i = new;
        }
    }
    uv_mm
}

/// Twice the signed area of a UV triangle (positive counter-clockwise).
fn uv_cross(u: [DVec2; 3]) -> f64 {
    (u[1] - u[0]).perp_dot(u[2] - u[0])
}

/// (surface area mm^2, UV area in UV units^2) summed over the triangles; the UV
/// area counts every triangle positive (mirrored ones too).
pub fn areas(positions: &[Vec3], uvs: &[Vec2], triangles: &[[u32; 3]]) -> (f64, f64) {
    let mut area = 0.0;
    let mut uv_area = 0.0;
    for tri in triangles {
        let p = tri.map(|i| positions[i as usize].as_dvec3());
        let u = tri.map(|i| uvs[i as usize].as_dvec2());
        area += 0.5 * (p[1] - p[0]).cross(p[2] - p[0]).length();
        uv_area += 0.5 * uv_cross(u).abs();
    }
    (area, uv_area)
}

/// Per-triangle stretch of `uv_mm` (already in mm): the ratio UV area / surface
/// area, its minimum, maximum and area-weighted RMS of `ratio - 1`; and the
/// number of mirrored triangles (clockwise in UV seen from outside).
pub fn measure_stretch(positions: &[Vec3], uv_mm: &[Vec2], triangles: &[[u32; 3]]) -> (UvStretch, usize) {
    let mut min = f64::INFINITY;
    let mut max = f64::NEG_INFINITY;
    let mut sum_w = 0.0;
    let mut sum_sq = 0.0;
    let mut mirrored = 0;
    for tri in triangles {
        let p = tri.map(|i| positions[i as usize].as_dvec3());
        let u = tri.map(|i| uv_mm[i as usize].as_dvec2());
        let area = 0.5 * (p[1] - p[0]).cross(p[2] - p[0]).length();
        let signed = 0.5 * uv_cross(u);
        if signed < 0.0 {
            mirrored += 1;
        }
        if area <= 0.0 {
            continue;
        }
        let ratio = signed.abs() / area;
        min = min.min(ratio);
        max = max.max(ratio);
        sum_w += area;
        sum_sq += area * (ratio - 1.0) * (ratio - 1.0);
    }
    if sum_w <= 0.0 {
        return (UvStretch { min: 0.0, max: 0.0, rms_deviation: 0.0 }, mirrored);
    }
    (UvStretch { min, max, rms_deviation: (sum_sq / sum_w).sqrt() }, mirrored)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_chart_is_counter_clockwise() {
        // A small triangle facing each chart's axis must project with positive area.
        for chart in Chart::ALL {
            let axis = match chart {
                Chart::PosX => DVec3::X,
                Chart::NegX => -DVec3::X,
                Chart::PosY => DVec3::Y,
                Chart::NegY => -DVec3::Y,
                Chart::PosZ => DVec3::Z,
                Chart::NegZ => -DVec3::Z,
            };
            assert_eq!(Chart::of_normal(axis), chart);
            // Build a counter-clockwise (seen from +axis) triangle around the axis.
            let t = axis.any_orthonormal_vector();
            let b = axis.cross(t);
            let p = [DVec3::ZERO, t, b].map(|q| (q + axis * 3.0).as_vec3());
            let u = p.map(|q| chart.project(q).as_dvec2());
            assert!(uv_cross(u) > 0.99, "{chart:?}: projected twice-area {}", uv_cross(u));
        }
    }

    #[test]
    fn split_cube_corner_keeps_positions() {
        // Three faces of a cube around the corner (1,1,1): three charts, so the
        // corner splits into three copies at one position.
        let mut positions = vec![
            Vec3::ONE,
            Vec3::new(0.0, 1.0, 1.0),
            Vec3::new(0.0, 0.0, 1.0),
            Vec3::new(1.0, 0.0, 1.0),
            Vec3::new(1.0, 0.0, 0.0),
            Vec3::new(1.0, 1.0, 0.0),
            Vec3::new(0.0, 1.0, 0.0),
        ];
        let mut normals = vec![Vec3::ONE.normalize(); positions.len()];
        let mut triangles = vec![[0u32, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 5], [0, 5, 6], [0, 6, 1]];
        let uv = auto_charts(&mut positions, &mut normals, &mut triangles);
        // Corner: 3 copies; vertices 1, 3, 5 are on two faces each: 1 extra copy each.
        assert_eq!(positions.len(), 7 + 2 + 3);
        assert_eq!(uv.len(), positions.len());
        for tri in &triangles {
            let p = tri.map(|i| positions[i as usize]);
            let n = (p[1] - p[0]).cross(p[2] - p[0]).as_dvec3();
            let chart = Chart::of_normal(n);
            for &i in tri {
                assert_eq!(uv[i as usize], chart.project(positions[i as usize]));
            }
        }
        let (area, uv_area) = areas(&positions, &uv, &triangles);
        assert!((area - 3.0).abs() < 1e-9 && (uv_area - 3.0).abs() < 1e-9);
        let (stretch, mirrored) = measure_stretch(&positions, &uv, &triangles);
        assert_eq!(mirrored, 0);
        assert_eq!((stretch.min, stretch.max, stretch.rms_deviation), (1.0, 1.0, 0.0));
    }
}
