//! The layered slab as the tracker sees it: the periodic base volume (the
//! shell, `0 <= z <= nz * h`) over the region below (`z < 0`), in the
//! base-volume frame (x, y along the plane, z up; millimetres).
//!
//! Space is cut into *layers*: layer `k` in `0..nz` is the slab of voxels
//! `[k h, (k + 1) h)`, layer -1 is everything below the shell, layer `nz`
//! the vacuum above the reference plane. A point carries its layer index
//! explicitly, so a point lying exactly on a plane `z = k h` belongs to the
//! layer its direction of travel enters, never to a rounding of `z / h`.
//! Each layer has its own per-channel majorant (the largest `sigma_t` of its
//! voxels), which is what delta and ratio tracking are run against.

use glam::DVec3;

use super::Below;
use crate::volume::BaseVolume;

/// A point inside the slab with the layer it is in (see the module doc).
#[derive(Clone, Copy, Debug)]
pub(crate) struct Point {
    /// Position, mm; x and y are kept wrapped into the tile `[0, nx h) x [0, ny h)`.
    pub p: DVec3,
    /// Layer index: -1 below the shell, `0..nz` a voxel layer, `nz` above.
    pub layer: i32,
}

/// The medium of the region below the shell, per channel.
#[derive(Clone, Copy, Debug)]
pub(crate) enum Region {
    /// A homogeneous scattering half-space: extinction (1/mm), albedo, HG g.
    Core { sigma_t: [f64; 3], albedo: [f64; 3], g: f64 },
    /// A perfect absorber; `radiance` is what it emits upward (zero for the
    /// plain absorber, the source radiance for the `diffuse_below` switch).
    Opaque { radiance: [f64; 3] },
}

/// What the medium is at a point, for one channel.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Medium {
    /// Extinction coefficient, 1/mm.
    pub sigma_t: f64,
    /// Single-scattering albedo.
    pub albedo: f64,
    /// Henyey-Greenstein asymmetry.
    pub g: f64,
}

/// The slab: volume, tile geometry, per-layer majorants and the region below.
pub(crate) struct Slab<'a> {
    volume: &'a BaseVolume,
    /// Voxel edge, mm.
    pub h: f64,
    /// Voxels along x, y, z.
    pub dims: [usize; 3],
    /// Tile size along x and y, mm.
    pub tile: [f64; 2],
    /// Per-layer majorant, indexed `layer + 1` (entry 0 is the region below).
    majorants: Vec<[f64; 3]>,
    /// The region below the shell.
    pub below: Region,
}

impl<'a> Slab<'a> {
    /// The slab of a (validated) volume over `below`.
    pub fn new(volume: &'a BaseVolume, below: &Below) -> Slab<'a> {
        let [nx, ny, nz] = volume.dims;
        let below = match below {
            Below::Core(c) => Region::Core { sigma_t: c.sigma_t(), albedo: c.albedo(), g: c.g as f64 },
            Below::Absorber => Region::Opaque { radiance: [0.0; 3] },
            Below::DiffuseSource { radiance } => Region::Opaque { radiance: radiance.map(f64::from) },
        };
        let mut majorants = vec![[0.0; 3]; nz + 1];
        if let Region::Core { sigma_t, .. } = below {
            majorants[0] = sigma_t;
        }
        for k in 0..nz {
            let m = &mut majorants[k + 1];
            for j in 0..ny {
                for i in 0..nx {
                    let s = volume.sigma_t[volume.index(i, j, k)];
                    for c in 0..3 {
                        m[c] = m[c].max(s[c] as f64);
                    }
                }
            }
        }
        let h = volume.voxel_size;
        Slab { volume, h, dims: volume.dims, tile: [nx as f64 * h, ny as f64 * h], majorants, below }
    }

    /// Number of voxel layers, as a layer index: the layer above the shell.
    #[inline]
    pub fn top_layer(&self) -> i32 {
        self.dims[2] as i32
    }

    /// Height of the plane `z = k h`, mm (the same expression everywhere, so
    /// that a crossing lands exactly on it).
    #[inline]
    pub fn plane(&self, k: i32) -> f64 {
        k as f64 * self.h
    }

    /// The majorant of `layer` for channel `c`, 1/mm (0 above the shell and
    /// in an opaque region, which the trackers stop at before asking).
    #[inline]
    pub fn majorant(&self, layer: i32, c: usize) -> f64 {
        if layer < -1 || layer >= self.top_layer() { 0.0 } else { self.majorants[(layer + 1) as usize][c] }
    }

    /// Distance along `d` from `pt` to the boundary of its layer, mm
    /// (infinite when travel never leaves the layer).
    #[inline]
    pub fn boundary_distance(&self, pt: &Point, d: DVec3) -> f64 {
        if d.z > 0.0 {
            ((self.plane(pt.layer + 1) - pt.p.z) / d.z).max(0.0)
        } else if d.z < 0.0 && pt.layer >= 0 {
            ((self.plane(pt.layer) - pt.p.z) / d.z).max(0.0)
        } else {
            f64::INFINITY
        }
    }

    /// Moves `pt` by `t` along `d` inside its layer, wrapping x and y.
    #[inline]
    pub fn advance(&self, pt: &mut Point, d: DVec3, t: f64) {
        pt.p += d * t;
        self.wrap(pt);
    }

    /// Moves `pt` to its layer's boundary (distance `t` along `d`) and into
    /// the next layer, placing z exactly on the plane.
    #[inline]
    pub fn cross(&self, pt: &mut Point, d: DVec3, t: f64) {
        pt.p += d * t;
        if d.z > 0.0 {
            pt.layer += 1;
            pt.p.z = self.plane(pt.layer);
        } else {
            pt.p.z = self.plane(pt.layer);
            pt.layer -= 1;
        }
        self.wrap(pt);
    }

    /// Wraps x and y into the tile (periodic boundary).
    #[inline]
    fn wrap(&self, pt: &mut Point) {
        for a in 0..2 {
            let mut v = pt.p[a].rem_euclid(self.tile[a]);
            // rem_euclid of a tiny negative number rounds to the period itself.
            if v >= self.tile[a] || !v.is_finite() {
                v = 0.0;
            }
            pt.p[a] = v;
        }
    }

    /// The medium at `pt` for channel `c`: the voxel containing it (a point
    /// on a voxel face belongs to the voxel with the larger index, clamped
    /// to the tile), or the core.
    #[inline]
    pub fn medium(&self, pt: &Point, c: usize) -> Medium {
        if pt.layer < 0 {
            return match self.below {
                Region::Core { sigma_t, albedo, g } => Medium { sigma_t: sigma_t[c], albedo: albedo[c], g },
                Region::Opaque { .. } => Medium { sigma_t: f64::INFINITY, albedo: 0.0, g: 0.0 },
            };
        }
        let [nx, ny, nz] = self.dims;
        let i = ((pt.p.x / self.h) as usize).min(nx - 1);
        let j = ((pt.p.y / self.h) as usize).min(ny - 1);
        let k = (pt.layer as usize).min(nz - 1);
        let n = self.volume.index(i, j, k);
        Medium {
            sigma_t: self.volume.sigma_t[n][c] as f64,
            albedo: self.volume.albedo[n][c] as f64,
            g: self.volume.g[n] as f64,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::volume::Voxel;

    #[test]
    fn layers_planes_and_lookup() {
        let mut v = BaseVolume::filled([2, 3, 2], 0.5, Voxel { sigma_t: [1.0; 3], albedo: [0.5; 3], g: 0.0 });
        v.set(1, 2, 1, Voxel { sigma_t: [4.0, 0.0, 2.0], albedo: [1.0; 3], g: 0.3 });
        let s = Slab::new(&v, &Below::Absorber);
        assert_eq!(s.majorant(1, 0), 4.0);
        assert_eq!(s.majorant(1, 1), 1.0);
        assert_eq!(s.majorant(0, 0), 1.0);
        assert_eq!(s.majorant(-1, 0), 0.0);
        assert_eq!(s.majorant(2, 0), 0.0);
        // Camera ray from the reference plane, down and sideways: wraps in x.
        let d = DVec3::new(-1.0, 0.0, -1.0).normalize();
        let mut pt = Point { p: DVec3::new(0.1, 1.2, 1.0), layer: 1 };
        let t = s.boundary_distance(&pt, d);
        assert!((t - 0.5 * 2f64.sqrt()).abs() < 1e-12);
        s.cross(&mut pt, d, t);
        assert_eq!((pt.layer, pt.p.z), (0, 0.5));
        assert!((pt.p.x - 0.6).abs() < 1e-12, "{}", pt.p.x);
        // A point exactly on a voxel face takes the larger index; at the tile edge it wraps.
        let on = Point { p: DVec3::new(0.5, 0.9, 0.75), layer: 1 };
        assert_eq!(s.medium(&on, 0).sigma_t, 1.0);
        let corner = Point { p: DVec3::new(0.99, 1.25, 0.5), layer: 1 };
        assert_eq!(s.medium(&corner, 0).sigma_t, 4.0);
        assert_eq!(s.medium(&corner, 2).g, 0.30000001192092896);
        let mut neg = Point { p: DVec3::new(-1e-300, -3.0, 0.2), layer: 0 };
        s.advance(&mut neg, DVec3::Z, 0.0);
        assert!(neg.p.x >= 0.0 && neg.p.x < 1.0 && (neg.p.y - 0.0).abs() < 1e-12);
        // Upward from the core region to the shell's bottom plane.
        let mut c = Point { p: DVec3::new(0.2, 0.2, -1.0), layer: -1 };
        let t = s.boundary_distance(&c, DVec3::Z);
        s.cross(&mut c, DVec3::Z, t);
        assert_eq!((c.layer, c.p.z), (0, 0.0));
        // Downward in the core never leaves it.
        assert!(s.boundary_distance(&Point { p: DVec3::ZERO, layer: -1 }, -DVec3::Z).is_infinite());
    }
}
